"""What ``qoq store compact`` costs and frees, and ``qoq store info``: a store of N trajectories x S steps at k
bins, a share of its trajectories discarded, compacted into a new folder (wall time, pairs/s, MB/s of the store
read, bytes before and after, the estimate ``store info`` gave), then both stores opened by a server (the start's
time: the copy holds fewer rows to read).

    python benchmarks/compact.py --out benchmarks/results/compact.json [--trajectories 2000] [--steps 20] [--k 4096]

The pairs' gradients are random unit vectors (the featurizer is swapped for a draw, as in store_ops.py): a
compaction reads and writes stored rows, it computes no gradient. The store is built in a temp folder and removed.
"""
from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402
from store_ops import ACT, OBS, _engine, _fake, _stored  # noqa: E402


def measure(n_traj: int, steps: int, k: int, discard: float) -> dict:
    from qoq.server.compact import compact
    from qoq.server.storedir import folder_bytes
    from qoq.server.core import LiveScorer
    from qoq.server.storeinfo import store_info

    root = Path(tempfile.mkdtemp(prefix="qoq_compact_"))
    try:
        eng = _engine(root, k)
        rng = np.random.default_rng(2)
        obs, act = rng.normal(size=(steps, OBS)).astype(np.float32), rng.normal(size=(steps, ACT)).astype(np.float32)
        sc = LiveScorer(eng, str(root / "store"), max_queue=1 << 16, max_batch=4096)
        per = max(1, 4096 // steps)
        for lo in range(0, n_traj, per):
            _stored(sc.submit([(f"t{i}", s, obs[s], act[s]) for i in range(lo, min(n_traj, lo + per))
                               for s in range(steps)]))
        gone = rng.choice(n_traj, int(round(discard * n_traj)), replace=False)
        for i in gone:
            sc.discard(f"t{i}")
        sc.close()
        t0 = time.perf_counter()
        info = store_info(root / "store")
        info_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        r = compact(root / "store", root / "small")
        wall = time.perf_counter() - t0
        starts = {}
        for name in ("store", "small"):
            t0 = time.perf_counter()
            LiveScorer(_fake(eng), str(root / name)).close()
            starts[name] = time.perf_counter() - t0
        return {"trajectories": n_traj, "pairs": r.pairs_before, "discarded_trajectories": len(gone),
                "pairs_after": r.pairs_after, "dim": eng.featurizer.dim, "compact_s": wall,
                "pairs_per_s": r.pairs_before / wall, "read_mb_per_s": folder_bytes(root / "store") / 2**20 / wall,
                "bytes_before": r.bytes_before, "bytes_after": r.bytes_after, "info_freed_estimate": info.freed_bytes,
                "info_s": info_s, "start_s_original": starts["store"], "start_s_compacted": starts["small"]}
    finally:
        shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    p = results_file.parser(__doc__)
    p.add_argument("--trajectories", type=int, default=2000, help="trajectories in the store")
    p.add_argument("--steps", type=int, default=20, help="pairs per trajectory")
    p.add_argument("--k", type=int, default=4096, help="OPORP bins (the stored vectors' width)")
    p.add_argument("--discard", type=float, default=0.3, help="share of the trajectories discarded")
    p.add_argument("--out", required=True, help="results file (JSON)")
    a = p.parse_args()
    if not 0 <= a.discard <= 1:
        raise SystemExit("--discard is a share: 0 to 1")
    out = results_file.prepare(a.out)
    r = measure(a.trajectories, a.steps, a.k, a.discard)
    print(f"{r['pairs']:,} pairs at dim {r['dim']}, {r['discarded_trajectories']:,} of {r['trajectories']:,} "
          f"trajectories discarded: compacted in {r['compact_s']:.1f} s ({r['pairs_per_s']:,.0f} pairs/s, "
          f"{r['read_mb_per_s']:.0f} MB/s read), {r['bytes_before'] / 2**20:.0f} MB -> {r['bytes_after'] / 2**20:.0f} MB "
          f"(store info's estimate: {r['info_freed_estimate'] / 2**20:.0f} MB freed, in {r['info_s']:.2f} s); a start "
          f"{r['start_s_original']:.2f} s -> {r['start_s_compacted']:.2f} s", flush=True)
    results_file.write(out, {"args": vars(a), "rows": [r]})


if __name__ == "__main__":
    main()
