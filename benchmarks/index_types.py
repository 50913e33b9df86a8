"""Flat vs IVF vs HNSW validation indexes: recall of the max and queries/s.

    python benchmarks/index_types.py --sizes 10000 100000 --dim 256 --queries 1000 --threads 1

Vectors are unit, clustered like gradient features (``--clusters`` Gaussian centres + noise);
queries come from the same distribution. The exact flat ``max_ip`` is the truth; "recall" is the
fraction of queries whose approximate max equals it (|diff| < 1e-5), "max err" the mean shortfall.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import faiss
import numpy as np

from qoq.indexer.index import IndexConfig, ValidationIndex

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402


def clustered(n: int, dim: int, clusters: int, seed: int, noise: float = 0.6) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = np.random.default_rng(0).normal(size=(clusters, dim)).astype(np.float32)
    v = centres[rng.integers(0, clusters, n)] + noise * rng.normal(size=(n, dim)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def run(n: int, dim: int, nq: int, clusters: int, configs: list[IndexConfig], noise: float = 0.6) -> list[dict]:
    base = clustered(n, dim, clusters, 1, noise)
    q = clustered(nq, dim, clusters, 2, noise)
    out, truth = [], None
    for cfg in configs:
        ix = ValidationIndex(dim, "bench", {}, cfg)
        per = 1000
        for i in range(0, n, per):  # trajectories of 1000 pairs
            ix.add(base[i:i + per], f"t{i // per}")
        t0 = time.perf_counter()
        ix.rebuild()
        build = time.perf_counter() - t0
        ix.max_ip(q[:10])
        best = float("inf")
        for _ in range(3):  # the best of 3 timed calls: one call's time moved 30x between identical runs
            t0 = time.perf_counter()
            got = ix.max_ip(q)
            best = min(best, time.perf_counter() - t0)
        qs = nq / best
        if truth is None:
            truth = got
        err = truth - got
        label = cfg.kind + (f" nlist={ix.ann_info().get('nlist')} nprobe={cfg.nprobe}" if cfg.kind == "ivf" else
                            f" M={cfg.hnsw_m} ef={cfg.ef_search}" if cfg.kind == "hnsw" else "")
        row = {"n": n, "index": label, "build_s": build, "qps": qs, "recall": float(np.mean(np.abs(err) < 1e-5)),
               "max_err": float(np.mean(err))}
        print(f"{n:>9} {label:<28} build {build:7.2f}s  {qs:10.0f} q/s  recall {row['recall']:.3f}  "
              f"mean max shortfall {row['max_err']:.2e}", flush=True)
        out.append(row)
    return out


def main() -> None:
    p = results_file.parser(__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--queries", type=int, default=1000)
    p.add_argument("--clusters", type=int, default=200)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--noise", type=float, default=1.5, help="per-dim noise around unit-variance centres")
    p.add_argument("--out", default="benchmarks/results/index_types.json")
    a = p.parse_args()
    results_file.prepare(a.out)
    faiss.omp_set_num_threads(a.threads)
    print(f"dim {a.dim}, {a.queries} queries, {a.clusters} clusters, noise {a.noise}, {a.threads} FAISS thread(s)")
    rows = []
    for n in a.sizes:
        nlist = max(16, int(4 * np.sqrt(n)))
        configs = [IndexConfig("flat"), IndexConfig("ivf", nlist=nlist, nprobe=8),
                   IndexConfig("ivf", nlist=nlist, nprobe=32), IndexConfig("hnsw", hnsw_m=32, ef_search=64),
                   IndexConfig("hnsw", hnsw_m=32, ef_search=256)]
        rows += run(n, a.dim, a.queries, a.clusters, configs, a.noise)
        results_file.write(a.out, {"args": vars(a), "rows": rows})
    print("When to switch: flat is exact and needs no build; it stays fast enough (>1k q/s per thread) up to\n"
          "~10^5 validation pairs at dim 256. Above that, IVF (nlist ~ 4 sqrt(n), nprobe 32) is the default\n"
          "choice: cheap to build, in-place adds/removals. HNSW gives the best speed/recall at 10^5-10^6 but\n"
          "its build is slow and every removal rebuilds the graph: use it for validation sets that rarely change.")


if __name__ == "__main__":
    main()
