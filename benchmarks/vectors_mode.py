"""What ``qoq serve --vectors disk`` saves and costs against the default ``--vectors memory``, in one run on one
store size: the server's resident memory once the store holds N pairs, and the time of an AddValidation (one
product against every stored vector) and a RemoveValidation (every stored vector searched again) with the
vectors in memory or read back from the store (the first of each apart, the median of the ones after); at two
sizes or more, the memory each added pair costs.

    python benchmarks/vectors_mode.py --out benchmarks/results/vectors_mode.json [--pairs 40000 80000] [--k 4096]

Each mode runs in a process of its own (resident memory is that process's), one after the other on a store
built the same way in a temp folder: the pairs' gradients are random unit vectors (the featurizer is swapped
for a draw, as in store_ops.py), the validation demos are featurized for real. ``rss_mb`` is the resident set
after the pairs are stored (the page cache holding the store's files is not in it). Also checked: both modes
end with the same stored maxes.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402
from store_ops import ACT, OBS, _stored  # noqa: E402


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS:")) / 1024


def _fake(eng):
    """Featurizing swapped for a draw seeded by the pair itself: the same pair gets the same unit vector in
    both processes, whatever micro-batch it is featurized in (batches follow timing)."""
    import zlib

    def draw(windows, actions):
        rows = [np.random.default_rng(zlib.crc32(np.ascontiguousarray(w).tobytes() + np.ascontiguousarray(a).tobytes()))
                .standard_normal(eng.featurizer.dim) for w, a in zip(windows, actions)]
        v = np.asarray(rows, np.float32)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    eng.featurize_windows = draw
    return eng


def _engine(root: Path, k: int):
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine
    from qoq.indexer.policies import build, save_checkpoint
    from qoq.indexer.train import TrainConfig, train_policy
    from qoq.indexer.trajectory import Trajectory

    import torch

    torch.manual_seed(0)  # (the same policy, so the same validation vectors, in both processes)
    rng = np.random.default_rng(0)
    demos = [Trajectory(f"v{i}", rng.normal(size=(8, OBS)), rng.normal(size=(8, ACT))) for i in range(3)]
    policy = build("mlp", obs_dim=OBS, action_dim=ACT, hidden=256)  # (more gradient entries than k)
    train_policy(policy, demos, TrainConfig(steps=5, batch_size=8), progress=False)
    eng = Engine.create("mlp", save_checkpoint(policy, root / "policy.pt"), projector=ProjectorConfig(proj_dim=k))
    eng.add_validation(demos[:1], "positive")
    eng.save(root / "index")
    return Engine.load(root / "index"), demos


def one_mode(vectors: str, pairs: int, k: int, repeats: int, maxes_out: str) -> dict:
    from qoq.server.core import LiveScorer

    root = Path(tempfile.mkdtemp(prefix=f"qoq_vectors_{vectors}_"))
    try:
        eng, demos = _engine(root, k)
        eng = _fake(eng)
        rss0 = _rss_mb()
        sc = LiveScorer(eng, str(root / "store"), max_queue=1 << 16, max_batch=4096, vectors=vectors)
        obs = np.random.default_rng(2).normal(size=(pairs, OBS)).astype(np.float32)
        act = np.random.default_rng(3).normal(size=(pairs, ACT)).astype(np.float32)
        steps = 50
        for lo in range(0, pairs, 4000):
            _stored(sc.submit([(f"t{i // steps}", i % steps, obs[i], act[i]) for i in range(lo, min(pairs, lo + 4000))]))
        sc.store.commit()
        out: dict = {"vectors": vectors, "pairs": pairs, "k": k, "rss_mb_before": rss0, "rss_mb": _rss_mb()}
        add, remove = [], []
        for _ in range(repeats + 1):  # (the first pair apart: a first read of the store's files costs more)
            t = time.perf_counter()
            sc.add_validation("positive", demos[1])
            add.append(time.perf_counter() - t)
            t = time.perf_counter()
            sc.remove_validation("positive", demos[1].trajectory_id)
            remove.append(time.perf_counter() - t)
        sc.add_validation("negative", demos[2])
        out["first_add_validation_s"], out["first_remove_validation_s"] = add[0], remove[0]
        out["add_validation_s"] = float(np.median(add[1:]))
        out["remove_validation_s"] = float(np.median(remove[1:]))
        np.save(maxes_out, np.stack(sc.pairs.maxes(), 1))
        out["rss_mb_after_changes"] = _rss_mb()
        sc.close()
        return out
    finally:
        shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    p = results_file.parser(__doc__)
    p.add_argument("--pairs", type=int, nargs="+", default=[40_000, 80_000],
                   help="stored pairs (two sizes or more: the memory each added pair costs is their slope)")
    p.add_argument("--k", type=int, default=4096, help="OPORP bins (the stored vectors' width)")
    p.add_argument("--repeats", type=int, default=3, help="add + remove pairs timed after the first (median)")
    p.add_argument("--out", required=True, help="results file (JSON)")
    p.add_argument("--one", choices=("memory", "disk"), help=argparse_hidden())
    p.add_argument("--maxes", help=argparse_hidden())
    a = p.parse_args()
    if a.one:  # (the child: one mode, its row as JSON on stdout)
        print(json.dumps(one_mode(a.one, a.pairs[0], a.k, a.repeats, a.maxes)))
        return
    out = results_file.prepare(a.out)
    sizes = []
    for n in a.pairs:
        rows, maxes = {}, {}
        with tempfile.TemporaryDirectory() as tmp:
            for mode in ("memory", "disk"):
                m = os.path.join(tmp, f"{mode}.npy")
                r = subprocess.run([sys.executable, __file__, "--pairs", str(n), "--k", str(a.k), "--repeats",
                                    str(a.repeats), "--out", str(out), "--one", mode, "--maxes", m],
                                   capture_output=True, text=True, check=False)
                if r.returncode:
                    raise SystemExit(f"the {mode} run failed:\n{r.stderr[-3000:]}")
                rows[mode] = json.loads(r.stdout.strip().splitlines()[-1])
                maxes[mode] = np.load(m)
                w = rows[mode]
                print(f"{mode:>6}: {n:,} pairs at k = {a.k}: RSS {w['rss_mb']:.0f} MB (from {w['rss_mb_before']:.0f}), "
                      f"AddValidation {w['add_validation_s']:.2f} s (first {w['first_add_validation_s']:.2f}), "
                      f"RemoveValidation {w['remove_validation_s']:.2f} s (first {w['first_remove_validation_s']:.2f})",
                      flush=True)
        mem, disk = rows["memory"], rows["disk"]
        sizes.append({"pairs": n, "rows": rows,
                      "rss_growth_mb": {m: rows[m]["rss_mb"] - rows[m]["rss_mb_before"] for m in rows},
                      "add_validation_disk_over_memory": disk["add_validation_s"] / mem["add_validation_s"],
                      "remove_validation_disk_over_memory": disk["remove_validation_s"] / mem["remove_validation_s"],
                      "max_abs_diff_of_maxes": float(np.max(np.abs(maxes["memory"] - maxes["disk"]))) if n else 0.0})
        z = sizes[-1]
        print(f"{n:,} pairs, disk / memory: AddValidation {z['add_validation_disk_over_memory']:.2f}x, "
              f"RemoveValidation {z['remove_validation_disk_over_memory']:.2f}x; RSS growth "
              f"{z['rss_growth_mb']['disk']:.0f} vs {z['rss_growth_mb']['memory']:.0f} MB; maxes differ by "
              f"{z['max_abs_diff_of_maxes']:.2g}", flush=True)
    summary: dict = {}
    if len(sizes) > 1 and sizes[-1]["pairs"] != sizes[0]["pairs"]:
        d = sizes[-1]["pairs"] - sizes[0]["pairs"]
        summary["rss_bytes_per_added_pair"] = {
            m: (sizes[-1]["rss_growth_mb"][m] - sizes[0]["rss_growth_mb"][m]) * 2**20 / d for m in ("memory", "disk")}
        print("RSS per added pair: " + ", ".join(f"{m} {v:,.0f} bytes" for m, v in
                                                  summary["rss_bytes_per_added_pair"].items())
              + f" (the vector alone: {4 * a.k:,} bytes)")
    summary["max_abs_diff_of_maxes"] = max(z["max_abs_diff_of_maxes"] for z in sizes)
    results_file.write(out, {"args": vars(a), "sizes": sizes, "summary": summary})


def argparse_hidden() -> str:
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    main()
