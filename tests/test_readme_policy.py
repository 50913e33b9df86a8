"""The README's "Bring your own policy" factory runs as written: trained, indexed with `--policy
my_policy:load`, ranked, and its exact scores are a per-pair autograd reference's."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np
import torch

from conftest import synthetic_trajectories
from qoq.cli.main import main
from qoq.indexer.storage import write_zarr

ROOT = Path(__file__).resolve().parents[1]


def _example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Bring your own policy", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    (code,) = [b for b in blocks if "def load(" in b]
    return code


def test_the_readme_factory_indexes_ranks_and_scores_as_the_reference(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_policy.py").write_text(_example())
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("my_policy", None)
    import my_policy

    torch.manual_seed(0)
    policy = my_policy.MyPolicy()
    torch.save(policy.state_dict(), tmp_path / "my_policy.pt")
    train, val = synthetic_trajectories(4, seed=1), synthetic_trajectories(2, good=True, seed=2, prefix="val")
    write_zarr(tmp_path / "train.zarr", train)
    write_zarr(tmp_path / "val.zarr", val)
    assert main(["index", "build", "--policy", "my_policy:load", "--checkpoint", str(tmp_path / "my_policy.pt"),
                 "--validation", str(tmp_path / "val.zarr"), "--out", str(tmp_path / "ix"), "--proj-dim", "none",
                 "--layers", "*"]) == 0
    assert main(["rank", "--index", str(tmp_path / "ix"), "--archive", str(tmp_path / "train.zarr"), "--out",
                 str(tmp_path / "r.csv")]) == 0
    capsys.readouterr()

    def unit_grads(trajs) -> np.ndarray:  # the obvious reference: one autograd.grad per pair
        params = list(policy.parameters())
        rows = []
        for t in trajs:
            for o, a in zip(t.obs, t.action):
                loss = policy.per_sample_loss(torch.tensor(o[None, None], dtype=torch.float32),
                                              torch.tensor(a[None], dtype=torch.float32))[0]
                g = torch.cat([x.reshape(-1) for x in torch.autograd.grad(loss, params)]).double()
                rows.append((g / g.norm()).numpy())
        return np.stack(rows)

    want = (unit_grads(train) @ unit_grads(val).T).max(axis=1)
    starts = np.cumsum([0] + [len(t) for t in train])
    means = {t.trajectory_id: want[lo:hi].mean() for t, lo, hi in zip(train, starts[:-1], starts[1:])}
    import csv

    got = {r["trajectory_id"]: float(r["score"]) for r in csv.DictReader(open(tmp_path / "r.csv"))}
    assert got.keys() == means.keys()
    np.testing.assert_allclose([got[k] for k in means], list(means.values()), atol=1e-5)
