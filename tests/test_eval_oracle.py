"""The oracle reference of ``qoq eval paper``: the training demos the simulator labels successful."""
from __future__ import annotations

import math

import numpy as np
import pytest

from qoq.eval.curation import Curated, oracle_trajectories
from qoq.indexer.trajectory import Trajectory


def _trajs(labels: list[bool]) -> list[Trajectory]:
    rng = np.random.default_rng(0)
    return [Trajectory(f"d{i}", rng.normal(size=(4 + i, 3)), rng.normal(size=(4 + i, 2)), success=ok)
            for i, ok in enumerate(labels)]


def test_the_oracle_keeps_successful_demos_only_and_at_most_the_budget():
    train = _trajs([True, False, True, True, False, True])
    labels = {t.trajectory_id: bool(t.success) for t in train}
    every = oracle_trajectories(train, labels, budget=4, seed=0)
    assert [t.trajectory_id for t in every.trajectories] == ["d0", "d2", "d3", "d5"] and every.accuracy(labels) == 1.0
    assert [t.trajectory_id for t in oracle_trajectories(train, labels, 6, 0).trajectories] == ["d0", "d2", "d3", "d5"]
    few = [oracle_trajectories(train, labels, 2, s) for s in range(6)]
    assert all(len(c.trajectories) == 2 and c.accuracy(labels) == 1.0 for c in few)
    assert [t.trajectory_id for t in few[0].trajectories] == [t.trajectory_id for t in oracle_trajectories(train, labels, 2, 0).trajectories]
    assert len({tuple(t.trajectory_id for t in c.trajectories) for c in few}) > 1  # (a seeded choice, not the first two)
    assert oracle_trajectories(train, {k: False for k in labels}, 3, 0).trajectories == []


def test_an_oracle_that_keeps_nothing_is_reported_not_trained(tmp_path, monkeypatch):
    pytest.importorskip("robosuite")
    import qoq.eval.experiment as experiment

    monkeypatch.setattr(experiment, "oracle_trajectories", lambda *a: Curated("oracle", []))
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "oracle_seed0.pt").write_bytes(b"an earlier run's")
    cfg = experiment.PaperConfig(pairs=3, n_validation=2, seeds=1, rollouts=1, rollout_horizon=10, rollout_workers=1,
                                 width=32, train_steps=10, br_steps=10, ablation_ks=(256,),
                                 ablation_layers=(("head", ("head.*",)),), budget_fractions=(1.0,),
                                 ablation_success=False)
    out = tmp_path / "run"
    res = experiment.Runner(cfg, out, progress=False).run()
    assert math.isnan(res["methods"]["oracle"]["success_rate"]["values"][0])
    assert res["per_seed"][0]["episodes"]["oracle"] == [] and res["pooled_success"]["oracle"]["episodes"] == 0
    assert res["pooled_success"]["oracle"]["fisher_p_vs_qoq"] is None  # (no rollouts: no test, not p = 1)
    assert not (out / "checkpoints" / "oracle_seed0.pt").exists() and (out / "checkpoints" / "qoq_seed0.pt").is_file()
    row = next(x for x in (out / "results.md").read_text().splitlines() if x.startswith("| Oracle (simulator labels) |"))
    assert row.split("|")[4].strip().startswith("—")
    pooled = next(x for x in (out / "results.md").read_text().splitlines()
                  if x.startswith("| Oracle (simulator labels) | 0 / 0"))
    assert pooled.rstrip(" |").split("|")[-1].strip() == "—"
