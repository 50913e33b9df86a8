"""An interrupted ``qoq eval paper`` resumes: a rerun takes the seeds the interrupted run finished (of the
same settings, data and code) and gives the results an uninterrupted run gives."""
from __future__ import annotations

import dataclasses
import json
import logging
import math

import numpy as np
import pytest

from qoq.eval import progress as seed_files


def _result(seed: int = 0, score: float = 0.25) -> seed_files.SeedResult:
    return seed_files.SeedResult(seed, {"seed": seed, "curation_accuracy": {"qoq": math.nan}, "success_rate": {"qoq": 1.0}},
                                 {"qoq": {"a": score, "b": math.nan, "c": -math.inf}}, {"train": 1.5},
                                 {"budget_sweep": {3: {"qoq": np.float64(1.0)}}} if seed == 0 else None,
                                 12 if seed == 0 else None,
                                 {"pair_scores": np.arange(5, dtype=np.float32) * score} if seed == 0 else {})


def test_seed_files_round_trip_and_other_keys_or_damage_are_run_again(tmp_path, caplog):
    for seed in (0, 1, 2):
        seed_files.save(tmp_path, "key-a", _result(seed))
    got = seed_files.load(tmp_path, "key-a", seeds=3)
    assert sorted(got) == [0, 1, 2]
    r = got[0]
    assert math.isnan(r.record["curation_accuracy"]["qoq"])  # (strict JSON's null came back as None: means failed)
    assert r.rankings["qoq"]["a"] == 0.25 and math.isnan(r.rankings["qoq"]["b"]) and r.rankings["qoq"]["c"] == -math.inf
    assert r.timings == {"train": 1.5} and r.n_gradient_params == 12 and r.ablations == {"budget_sweep": {"3": {"qoq": 1.0}}}
    np.testing.assert_array_equal(r.score_dump["pair_scores"], np.arange(5, dtype=np.float32) * 0.25)
    assert r.score_dump["pair_scores"].dtype == np.float32 and got[1].score_dump == {}
    assert sorted(seed_files.load(tmp_path, "key-a", seeds=1)) == [0]  # (a run of fewer seeds)
    with caplog.at_level(logging.INFO):
        assert seed_files.load(tmp_path, "key-b", seeds=3) == {}  # other settings, data or code
    assert "progress of other settings" in caplog.text
    # another run's seed 0 (key b) replaced the file: key a never reads its arrays beside a's record, nor b a's
    seed_files.save(tmp_path, "key-b", _result(0, score=2.0))
    assert 0 not in seed_files.load(tmp_path, "key-a", seeds=3)
    np.testing.assert_array_equal(seed_files.load(tmp_path, "key-b", seeds=1)[0].score_dump["pair_scores"],
                                  np.arange(5, dtype=np.float32) * 2.0)
    (tmp_path / "progress" / "seed_1.json").write_text("{not json")
    (tmp_path / "progress" / "seed_0_key-b.npz").unlink()
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        assert sorted(seed_files.load(tmp_path, "key-b", seeds=3)) == []
        assert sorted(seed_files.load(tmp_path, "key-a", seeds=3)) == [2]
    assert caplog.text.count("unreadable progress") == 3  # (seed 1 twice, seed 0's arrays once)
    seed_files.save(tmp_path, "key-b", _result(3))
    seed_files.clear(tmp_path, key="key-a")  # a run of key a wrote its results: its seeds stay, key b's go
    assert sorted(p.name for p in (tmp_path / "progress").iterdir()) == ["seed_2.json"]
    seed_files.clear(tmp_path)
    assert not (tmp_path / "progress").exists()


def test_clearing_progress_takes_the_temp_files_of_killed_writes_with_it(tmp_path):
    """A kill mid-save left a temp file of its own in progress/, which the folder then never lost."""
    import os
    import subprocess
    import time

    from qoq.indexer.files import STALE_AFTER_S

    gone = subprocess.Popen(["true"])
    gone.wait()
    seed_files.save(tmp_path, "k", _result(1))
    d = tmp_path / "progress"
    left = d / f".seed_0_k.npz.{gone.pid}-0badc0de.tmp"
    left.write_bytes(b"half")
    os.utime(left, (time.time() - STALE_AFTER_S - 5,) * 2)
    seed_files.clear(tmp_path, key="other")
    assert not d.exists()


def test_clearing_progress_never_raises_on_odd_contents(tmp_path):
    """It runs after the results are written: a folder named like a seed file, undecodable bytes, a record
    naming another seed's file as its arrays made the run end in a traceback (or deleted that file)."""
    seed_files.save(tmp_path, "k", _result(0))
    seed_files.save(tmp_path, "k", _result(5))
    d = tmp_path / "progress"
    (d / "seed_1.json").mkdir()
    (d / "x.npz").mkdir()
    (d / "seed_6.json").write_bytes(b"\xff\xfe")
    doc = json.loads((d / "seed_5.json").read_text())
    doc["score_arrays"] = {"file": 7, "names": []}
    (d / "seed_5.json").write_text(json.dumps(doc))
    (d / "notes.txt").write_text("mine")
    seed_files.clear(tmp_path, key="k")
    assert sorted(p.name for p in d.iterdir()) == ["notes.txt", "seed_0.json", "seed_0_k.npz", "seed_1.json",
                                                   "seed_5.json", "x.npz"]
    assert not seed_files.load(tmp_path, "k", seeds=9).get(1)  # (the folder costs nothing)


def test_the_resume_key_covers_settings_data_and_code_but_not_the_seed_count(tmp_path, monkeypatch):
    from qoq.eval.experiment import PaperConfig

    stats = tmp_path / "stats.json"
    stats.write_text('{"pairs": 3}')
    key = seed_files.resume_key(PaperConfig(), stats)
    assert seed_files.resume_key(PaperConfig(seeds=7, rollout_workers=1), stats) == key
    assert seed_files.resume_key(PaperConfig(budget=4), stats) != key
    stats.write_text('{"pairs": 4}')
    assert seed_files.resume_key(PaperConfig(), stats) != key
    stats.write_text('{"pairs": 3}')
    src = tmp_path / "code.py"
    src.write_text("x = 1")
    monkeypatch.setattr(seed_files, "_sources", lambda: [src])
    with_code = seed_files.resume_key(PaperConfig(), stats)
    src.write_text("x = 2")
    assert seed_files.resume_key(PaperConfig(), stats) != with_code


def _diff(a: object, b: object, at: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _diff(a.get(k), b.get(k), f"{at}/{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in _diff(x, y, f"{at}[{i}]")]
    return [] if a == b else [f"{at}: {a!r} != {b!r}"]


@pytest.mark.sim
@pytest.mark.slow
def test_a_paper_run_interrupted_after_a_seed_resumes_with_the_results_of_an_uninterrupted_run(tmp_path, monkeypatch):
    pytest.importorskip("robosuite")
    from qoq.eval.experiment import PaperConfig, Runner

    cfg = PaperConfig(pairs=3, n_validation=2, seeds=2, rollouts=1, rollout_horizon=10, rollout_workers=1,
                      width=32, train_steps=10, br_steps=10, ablation_ks=(256,), ablation_layers=(("head", ("head.*",)),),
                      budget_fractions=(1.0,), ablation_success=False)
    out = tmp_path / "run"
    whole = Runner(cfg, out, progress=False).run()
    assert sorted(p.name for p in (out / "progress").glob("seed_*.json")) == ["seed_0.json", "seed_1.json"]
    real, ran = Runner._seed, []

    def count(self, seed, *a):
        ran.append(seed)
        return real(self, seed, *a)

    # a rerun of these settings takes every seed, one with a seed more runs that one alone (each seed ran again)
    monkeypatch.setattr(Runner, "_seed", count)
    assert Runner(cfg, out, progress=False).run()["resumed"]["seeds"] == [0, 1] and ran == []
    more = Runner(dataclasses.replace(cfg, seeds=3), out, progress=False).run()
    assert ran == [2] and more["resumed"]["seeds"] == [0, 1] and more["seeds"] == [0, 1, 2]
    seed_files.clear(out)  # (from here: a run interrupted from scratch)
    ran.clear()

    def stop_at_seed_1(self, seed, *a):
        if seed == 1:
            raise KeyboardInterrupt
        ran.append(seed)
        return real(self, seed, *a)

    monkeypatch.setattr(Runner, "_seed", stop_at_seed_1)
    with pytest.raises(KeyboardInterrupt):
        Runner(cfg, out, progress=False).run()
    assert (out / "progress" / "seed_0.json").is_file() and ran == [0]
    monkeypatch.setattr(Runner, "_seed", count)
    ran.clear()
    resumed = Runner(cfg, out, progress=False).run()
    assert ran == [1]  # seed 0 came from the interrupted run

    def strip(res: dict) -> dict:  # (wall times aside: the k ablation's seconds too)
        res = json.loads(json.dumps({k: v for k, v in res.items() if k not in ("timings_s", "resumed")}, default=str))
        for v in res["ablations"]["proj_dim"].values():
            v.pop("seconds")
        return res

    a, b = strip(resumed), strip(whole)
    assert a == b, _diff(a, b)
    assert resumed["resumed"]["seeds"] == [0] and resumed["resumed"]["timings_s"]["train"] > 0
    assert "Seed 0 came from an earlier run" in (out / "results.md").read_text()
    assert sorted(p.name for p in (out / "progress").glob("seed_*.json")) == ["seed_0.json", "seed_1.json"]
    ran.clear()
    Runner(cfg, out, progress=False, resume=False).run()  # (--no-resume)
    assert ran == [0, 1]


def test_a_seed_file_whose_arrays_fail_to_write_leaves_nothing_behind(tmp_path, monkeypatch):
    """np.savez failing (a full disk) left its .tmp.npz in the progress folder for good (the write-failure hunt)."""
    import errno

    real = np.savez

    def full(f, **arrays):
        if hasattr(f, "write"):
            f.write(b"PK\x03\x04 cut")
        else:  # (a path)
            open(f, "wb").write(b"PK\x03\x04 cut")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    with pytest.raises(OSError, match="No space left"):
        seed_files.save(tmp_path, "key-a", _result(0))
    assert [p.name for p in (tmp_path / seed_files.PROGRESS).iterdir()] == []
    monkeypatch.setattr(np, "savez", real)
    seed_files.save(tmp_path, "key-a", _result(0))
    assert sorted(seed_files.load(tmp_path, "key-a", seeds=1)) == [0]
