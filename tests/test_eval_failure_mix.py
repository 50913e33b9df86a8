"""The paired dataset's failure mix (``--failure-mix``): parsing, the per-pair modes it gives, and
when a recorded dataset is reused."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from qoq.eval.experiment import PaperConfig, stats_differ
from qoq.eval.paired import BAD_MODE_MIX, bad_modes, format_failure_mix, parse_failure_mix

ROOT = Path(__file__).resolve().parents[1]


def test_parse_failure_mix():
    assert parse_failure_mix("toss=0.6,drop=0.2,wrong_bin=0.2") == BAD_MODE_MIX
    assert parse_failure_mix("toss") == (("toss", 1.0),)
    assert parse_failure_mix(" drop=0.5, wrong_bin=0.5 ") == (("drop", 0.5), ("wrong_bin", 0.5))
    assert parse_failure_mix(format_failure_mix(BAD_MODE_MIX)) == BAD_MODE_MIX
    for bad, says in (("fling=1", "unknown failure mode"), ("toss=0.5,toss=0.5", "twice"),
                      ("toss=0.5,drop=0.2", "sum to 1"), ("toss=x", "not a number"), ("toss=1.5,drop=-0.5", "outside"),
                      ("", "sum to 1")):
        with pytest.raises(ValueError, match=says):
            parse_failure_mix(bad)


def test_bad_modes_follow_the_mix():
    assert Counter(bad_modes(100, 0)) == {"toss": 60, "drop": 20, "wrong_bin": 20}
    assert bad_modes(100, 3, (("toss", 1.0),)) == ["toss"] * 100
    assert Counter(bad_modes(10, 0, (("drop", 0.5), ("wrong_bin", 0.5)))) == {"drop": 5, "wrong_bin": 5}
    assert Counter(bad_modes(7, 0, (("toss", 0.0), ("drop", 1.0)))) == {"drop": 7}
    assert bad_modes(50, 1) != bad_modes(50, 2)  # shuffled by the seed
    zero_first = (("toss", 0.0), ("drop", 0.5), ("wrong_bin", 0.5))  # a share of 0 gets none (got the rest)
    assert Counter(bad_modes(5, 0, zero_first)) == {"drop": 3, "wrong_bin": 2}
    assert Counter(bad_modes(3, 0, zero_first)) == {"drop": 1, "wrong_bin": 2}  # (raised: did not fit)
    for n in range(1, 30):  # rounded counts that would not fit fall back to largest remainders
        c = Counter(bad_modes(n, 0, (("toss", 0.2), ("drop", 0.4), ("wrong_bin", 0.4))))
        assert sum(c.values()) == n and all(abs(c[m] - f * n) < 1.5 for m, f in (("drop", 0.4), ("wrong_bin", 0.4)))


def test_the_default_mix_reproduces_the_committed_dataset():
    """eval/results/can was recorded before the mix was configurable: same modes per pair."""
    meta = json.loads((ROOT / "eval/results/can/data/stats.json").read_text())["trajectory_meta"]["train"]
    modes = bad_modes(100, 0)
    bad = [m for m in meta.values() if m["mode"] != "good"]
    assert len(bad) == 100 and all(m["mode"] == modes[m["pair"]] for m in bad)


def test_a_recorded_dataset_is_reused_only_when_it_matches():
    cfg = PaperConfig()
    old = {"n_train": 200, "n_validation": 10, "seed": 0}  # stats.json from before n_pairs / failure_mix
    assert not stats_differ(old, cfg)
    assert not stats_differ({**old, "n_pairs": 100, "failure_mix": "toss=0.6,drop=0.2,wrong_bin=0.2"}, cfg)
    assert stats_differ({**old, "failure_mix": "toss=1"}, cfg)
    assert stats_differ(old, PaperConfig(failure_mix=(("toss", 1.0),)))
    assert not stats_differ({**old, "failure_mix": "toss=1"}, PaperConfig(failure_mix=(("toss", 1.0),)))
    assert stats_differ(old, PaperConfig(pairs=3)) and stats_differ({**old, "seed": 1}, cfg)
    # modes of share 0 get no demos: one recording (it was recorded again); another order is another shuffle
    toss = PaperConfig(failure_mix=(("toss", 1.0), ("drop", 0.0)))
    assert not stats_differ({**old, "failure_mix": "toss=1"}, toss)
    assert not stats_differ({**old, "failure_mix": "drop=0,toss=1,wrong_bin=0"}, PaperConfig(failure_mix=(("toss", 1.0),)))
    assert not stats_differ({**old, "failure_mix": "toss=0.6,wrong_bin=0,drop=0.4"},
                            PaperConfig(failure_mix=(("toss", 0.6), ("drop", 0.4))))
    assert stats_differ({**old, "failure_mix": "drop=0.2,toss=0.6,wrong_bin=0.2"}, cfg)
    assert stats_differ({**old, "failure_mix": "garbage"}, cfg) and stats_differ({**old, "failure_mix": 3}, cfg)
    # shares past 6 digits: the stats hold them as format_failure_mix wrote them (:g), equal for the rerun
    for fine in ((("toss", 0.1234567), ("drop", 0.8765433)),
                 (("toss", 0.3333333), ("drop", 0.3333333), ("wrong_bin", 0.3333334))):
        assert not stats_differ({**old, "failure_mix": format_failure_mix(fine)}, PaperConfig(failure_mix=fine))
    assert stats_differ({**old, "failure_mix": "toss=0.5,drop=0.5"}, PaperConfig(failure_mix=(("toss", 0.6), ("drop", 0.4))))
    assert not stats_differ({**old, "failure_mix": "toss"}, PaperConfig(failure_mix=(("toss", 1.0),)))  # (toss=1)
    thirds = (("toss", 0.3333333), ("drop", 0.3333333), ("wrong_bin", 0.3333334))  # stats of before: 6 digits
    assert not stats_differ({**old, "failure_mix": "toss=0.333333,drop=0.333333,wrong_bin=0.333333"},
                            PaperConfig(failure_mix=thirds))


def test_cli_rejects_a_bad_mix(capsys):
    from qoq.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["eval", "make-paired", "--failure-mix", "toss=0.5", "--out", "x.zarr"])
    assert e.value.code == 2 and "sum to 1" in capsys.readouterr().err
