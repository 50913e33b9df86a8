"""``qoq eval diagnose``: why does QoQ keep the trajectories it keeps? On a results folder of
``qoq eval paper`` (its data and all-data checkpoint), break the curation down by failure mode and
re-score under variants of the validation set, layers, projection and aggregation."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from qoq.indexer.config import ProjectorConfig
from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput
from qoq.indexer.scoring import default_budget
from qoq.indexer.storage import read_zarr, write_json_atomic

from .curation import by_trajectory

VARIANTS = {
    # name: (validation store, layer patterns or None for the policy default, k, aggregate)
    "default (grasp-and-move validation, blocks+head, k=8192, max)": ("validation_grasp_move", None, 8192, "max"),
    "full validation demos (with reaching)": ("validation", None, 8192, "max"),
    "head only": ("validation_grasp_move", ["ln_f.*", "head.*"], 8192, "max"),
    "all parameters": ("validation_grasp_move", ["*"], 8192, "max"),
    "k = 32768": ("validation_grasp_move", None, 32768, "max"),
    "mean influence": ("validation_grasp_move", None, 8192, "mean"),
}


def diagnose(results_dir: str | Path, seed: int = 0) -> dict:
    d = Path(results_dir)
    res = d / "results.json"
    policy = json.loads(res.read_text())["config"]["policy"] if res.exists() else "transformer"
    train = read_zarr(d / "data" / "train.zarr")
    meta = json.loads((d / "data" / "stats.json").read_text())["trajectory_meta"]["train"]
    ckpt = d / "checkpoints" / f"all_data_seed{seed}.pt"
    labels = {t.trajectory_id: bool(t.success) for t in train}
    budget = default_budget(len(train), [t.success for t in train])
    modes = Counter(meta[t.trajectory_id]["mode"] for t in train)
    out: dict = {"checkpoint": str(ckpt), "budget": budget, "modes": dict(modes), "variants": {}}
    for name, (val, layers, k, agg) in VARIANTS.items():
        try:
            eng = Engine.create(policy, ckpt, layers, ProjectorConfig(k))
        except InvalidInput as e:  # e.g. layer patterns of another policy class
            out["variants"][name] = {"skipped": str(e)}
            continue
        eng.add_validation(read_zarr(d / "data" / f"{val}.zarr"))
        scores = eng.score(train, (agg,))[agg]
        cur, ranking = by_trajectory(name, train, scores, budget)
        kept = {t.trajectory_id for t in cur.trajectories}
        out["variants"][name] = {
            "curation_accuracy": cur.accuracy(labels),
            "kept_by_mode": dict(Counter(meta[t]["mode"] for t in kept)),
            "mean_rank_by_mode": {m: sum(ranking.index(t) + 1 for t in ranking if meta[t]["mode"] == m) / n
                                  for m, n in modes.items()},
        }
    write_json_atomic(d / "diagnosis.json", out)
    return out


def format_diagnosis(out: dict) -> str:
    modes = sorted(out["modes"])
    lines = [f"budget {out['budget']}; training trajectories by mode: {out['modes']}", "",
             "| variant | curation accuracy | kept bad demos by mode | mean rank by mode |", "|---|---|---|---|"]
    for name, v in out["variants"].items():
        if "skipped" in v:
            lines.append(f"| {name} | skipped: {v['skipped']} | | |")
            continue
        bad = {m: c for m, c in v["kept_by_mode"].items() if m != "good"}
        ranks = ", ".join(f"{m} {v['mean_rank_by_mode'][m]:.0f}" for m in modes)
        lines.append(f"| {name} | {100 * v['curation_accuracy']:.1f} | {bad or 'none'} | {ranks} |")
    return "\n".join(lines)
