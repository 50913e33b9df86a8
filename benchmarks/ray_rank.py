"""Pairs/s of ``qoq rank``: single process vs Ray Data with 1 and 2 local workers, same run.

    python benchmarks/ray_rank.py --trajectories 64 --steps 32 --width 64 --proj-dim 512

Builds a synthetic archive, trains a small MLP briefly, builds a validation index, then times each
path end to end (Ray times include actor start-up and the engine load in each actor) and checks that
every path gives the same pair scores to ``SCORE_TOLERANCE`` (exits 1 otherwise).
"""
from __future__ import annotations

import shutil
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import synthetic_trajectories  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402

SCORE_TOLERANCE = 1e-5  # float32 noise of other featurizer batches (blocks cut them elsewhere): ~1e-7 measured


def main() -> None:
    p = results_file.parser(__doc__)
    p.add_argument("--trajectories", type=int, default=64)
    p.add_argument("--steps", type=int, default=32)
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--proj-dim", type=int, default=512)
    p.add_argument("--block-size", type=int, default=8)
    p.add_argument("--out", default="benchmarks/results/ray_rank.json")
    a = p.parse_args()
    results_file.prepare(a.out)

    import ray
    import torch

    from qoq.cli.main import main as qoq
    from qoq.indexer.engine import Engine
    from qoq.indexer.ray_rank import check_ray_address, rank_ray

    if os.environ.get("RAY_ADDRESS"):  # (before the single-process run: Ray retries a dead address for minutes)
        try:
            check_ray_address(os.environ["RAY_ADDRESS"])
        except Exception as e:  # noqa: BLE001 -- InvalidInput: one line, not a traceback
            sys.exit(f"benchmarks/ray_rank.py: {e}")
    from qoq.indexer.storage import read_archive, write_zarr

    torch.set_num_threads(1)
    d = Path(tempfile.mkdtemp(prefix="qoq-ray-bench-"))
    write_zarr(d / "train.zarr", synthetic_trajectories(a.trajectories, seed=1, t=a.steps))
    write_zarr(d / "val.zarr", synthetic_trajectories(4, good=True, seed=2, prefix="val", t=a.steps))
    qoq(["train", "--archive", str(d / "train.zarr"), "--policy", "mlp", "--out", str(d / "p.pt"), "--steps", "50",
         "--width", str(a.width)])
    qoq(["index", "build", "--policy", "mlp", "--checkpoint", str(d / "p.pt"), "--validation", str(d / "val.zarr"),
         "--out", str(d / "ix"), "--proj-dim", str(a.proj_dim)])
    trajs = read_archive(d / "train.zarr")
    pairs = sum(len(t) for t in trajs)
    print(f"\n{len(trajs)} trajectories, {pairs} pairs, mlp width {a.width}, proj dim {a.proj_dim}, "
          f"block {a.block_size} trajectories, 1 torch thread per process")

    t0 = time.perf_counter()
    _, ref = Engine.load(d / "ix").rank(trajs)
    single = time.perf_counter() - t0
    print(f"{'single process':<18} {single:7.2f}s  {pairs / single:9.0f} pairs/s")
    rows = {"pairs": pairs, "args": vars(a), "single_process_pairs_per_s": pairs / single}
    if os.environ.get("RAY_ADDRESS"):  # a running cluster: join it (num_cpus may not be given then)
        ray.init(log_to_driver=False, configure_logging=False)
    else:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    for workers in (1, 2):
        t0 = time.perf_counter()
        _, got = rank_ray(d / "ix", trajs, num_workers=workers, trajectories_per_block=a.block_size)
        dt = time.perf_counter() - t0
        print(f"{f'ray, {workers} worker(s)':<18} {dt:7.2f}s  {pairs / dt:9.0f} pairs/s  "
              f"max |diff| vs single {np.max(np.abs(got - ref)):.1e}")
        rows[f"ray_{workers}_workers_pairs_per_s"] = pairs / dt
        rows[f"ray_{workers}_workers_max_abs_diff"] = float(np.max(np.abs(got - ref)))
    ray.shutdown()
    worst = max(rows[f"ray_{w}_workers_max_abs_diff"] for w in (1, 2))
    if worst > SCORE_TOLERANCE:  # (blocks cut the featurizer's batches elsewhere: float32 noise, ~1e-7, not more)
        raise SystemExit(f"Ray's pair scores differ from single-process ones by {worst:.1e} > {SCORE_TOLERANCE:g}")
    rows["scaling_efficiency_2_vs_1"] = rows["ray_2_workers_pairs_per_s"] / (2 * rows["ray_1_workers_pairs_per_s"])
    out = results_file.write(a.out, rows)
    print(f"wrote {out}")
    shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
