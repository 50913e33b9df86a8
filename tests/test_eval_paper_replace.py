"""A rerun of `qoq eval paper` with other settings in a folder holding finished results (a typo'd flag deleted an
hour's results and the recording without a word: the adopter's walkthrough) is refused without --replace."""
from __future__ import annotations

import dataclasses
import json

import pytest

from qoq.cli.main import main

pytest.importorskip("robosuite")


def _finished(out, **cfg):
    from qoq.eval.paper_config import PaperConfig, check_paper_out

    c = PaperConfig(**cfg)
    out.mkdir()
    check_paper_out(out)
    results = {"config": json.loads(json.dumps(dataclasses.asdict(c), default=list)), "training_id": c.training_id(),
               "methods": {}, "seeds": list(range(c.seeds))}
    (out / "results.json").write_text(json.dumps(results))
    return (out / "results.json").read_text()


def _fake_run(monkeypatch, ran):
    from qoq.eval import experiment

    def run(self):
        ran.append(self.cfg)
        return {"methods": {}, "kendall_w": {}}
    monkeypatch.setattr(experiment.Runner, "run", run)


def test_other_settings_are_refused_without_replace_and_named(tmp_path, monkeypatch, capsys):
    out, ran = tmp_path / "run", []
    before = _finished(out, pairs=20, n_validation=4, train_steps=300, seeds=2)
    _fake_run(monkeypatch, ran)
    argv = ["eval", "paper", "--out", str(out), "--pairs", "20", "--validation", "4", "--seeds", "2"]
    assert main([*argv, "--train-steps", "350", "--failure-mix", "toss"]) == 2
    err = capsys.readouterr().err
    assert "holds the finished results of a run with other settings" in err and "--replace" in err
    assert "train-steps 300 -> 350" in err and "failure-mix toss=0.6,drop=0.2,wrong_bin=0.2 -> toss=1" in err
    assert (out / "results.json").read_text() == before and not ran  # nothing touched, nothing run
    assert main([*argv, "--train-steps", "350", "--replace"]) == 0 and len(ran) == 1
    assert "note: replacing the results" in capsys.readouterr().err


def test_the_same_settings_with_more_seeds_need_no_replace(tmp_path, monkeypatch, capsys):
    out, ran = tmp_path / "run", []
    _finished(out, pairs=20, n_validation=4, train_steps=300, seeds=2)
    _fake_run(monkeypatch, ran)
    argv = ["eval", "paper", "--out", str(out), "--pairs", "20", "--validation", "4", "--train-steps", "300"]
    assert main([*argv, "--seeds", "3", "--rollout-workers", "1"]) == 0 and len(ran) == 1
    assert "replacing" not in capsys.readouterr().err


def test_a_failure_mix_written_otherwise_is_the_same_and_fewer_seeds_get_a_note(tmp_path, monkeypatch, capsys):
    """`toss=1,drop=0` is the recording `toss` made (modes of share 0 aside): it was refused as other settings. Fewer
    --seeds rewrote a 2-seed run's results with one, without a word."""
    out, ran = tmp_path / "run", []
    _finished(out, pairs=20, n_validation=4, train_steps=300, seeds=2, failure_mix=(("toss", 1.0),))
    _fake_run(monkeypatch, ran)
    argv = ["eval", "paper", "--out", str(out), "--pairs", "20", "--validation", "4", "--train-steps", "300"]
    assert main([*argv, "--seeds", "2", "--failure-mix", "toss=1,drop=0"]) == 0 and len(ran) == 1
    assert "replacing" not in capsys.readouterr().err
    assert main([*argv, "--seeds", "1", "--failure-mix", "toss"]) == 0
    assert "holds the results of 2 seeds; this run rewrites them with seeds 0..0" in capsys.readouterr().err
