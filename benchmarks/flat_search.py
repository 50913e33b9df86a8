"""Exact flat ``max_ip`` for the server's micro-batches: ValidationIndex's BLAS path (one matrix
product over a zero-copy view of the stored vectors) vs FAISS's own ``IndexFlatIP.search(q, 1)``,
side by side in one run, with the largest score difference between them.

    python benchmarks/flat_search.py --out benchmarks/results/flat_search.json

``numpy_ms`` is the same product through numpy's BLAS (the first implementation); the index
uses torch's, which is faster for a few queries here. ``blas_ms`` is what the index does: under
``FLAT_GEMV_BELOW`` queries, groups of 3 query rows (``q @ x.T``, streaming the set once per group:
``grouped_ms``) or one sgemm (``x @ q.T``, which packs the whole set, about 3x one pass:
``one_product_ms``), whichever its first call of that batch size timed faster on this machine
(``chosen``); from there on one sgemm.

Shapes: the paper run's validation set (1087 grasp-and-move pairs, k = 8192) and a larger one
(20000 x 2048). FAISS answers small query batches one query at a time, streaming the whole set
from memory for each; the BLAS path streams it once per batch.
"""
from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # like the server's default (before numpy/faiss)

import numpy as np  # noqa: E402

import qoq.indexer.flat as flat_mod  # noqa: E402
from qoq.indexer.index import ValidationIndex  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402
from cpus import cpu_model  # noqa: E402
from timing import best_ms  # noqa: E402


def _numpy_max_ip(index, q: np.ndarray) -> np.ndarray:
    """The previous BLAS path: the same product through numpy's BLAS instead of torch's."""
    import faiss

    flat = faiss.downcast_index(index.index)
    xb = faiss.rev_swig_ptr(flat.get_xb(), flat.ntotal * flat.d).reshape(flat.ntotal, flat.d)
    return (xb @ q.T).max(axis=0)


def run(n: int, dim: int, batches: list[int], reps: int) -> dict:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(n, dim)).astype(np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    ix = ValidationIndex(dim, "bench")
    for i in range(0, n, 100):
        ix.add(v[i:i + 100], f"t{i // 100}")
    faiss_index = ix._sets["positive"].index  # the IndexIDMap2(IndexFlatIP) max_ip used to search
    rows = []
    for b in batches:
        q = rng.normal(size=(b, dim)).astype(np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        fa = best_ms(lambda: faiss_index.search(q, 1), reps)
        nu = best_ms(lambda: _numpy_max_ip(faiss_index, q), reps)
        bl = best_ms(lambda: ix.max_ip(q), reps)  # (its first call times the two small-batch paths)
        real = flat_mod._grouped_wins
        try:  # each small-batch path forced, side by side with the index's measured choice
            flat_mod._grouped_wins = lambda qt, xb: True
            grouped = best_ms(lambda: ix.max_ip(q), reps)
            flat_mod._grouped_wins = lambda qt, xb: False
            one = best_ms(lambda: ix.max_ip(q), reps)
        finally:
            flat_mod._grouped_wins = real
        diff = float(np.abs(ix.max_ip(q) - faiss_index.search(q, 1)[0][:, 0]).max())
        if b >= flat_mod.FLAT_BLAS_BELOW:
            chose = "faiss"
        elif b >= flat_mod.FLAT_GEMV_BELOW or not flat_mod._plan.get((b, int(np.log2(n * dim))), True):
            chose = "one product"
        else:
            chose = "groups of 3"
        rows.append({"batch": b, "faiss_ms": fa, "numpy_ms": nu, "blas_ms": bl, "grouped_ms": grouped,
                     "one_product_ms": one, "chosen": chose,
                     "speedup": fa / bl, "speedup_vs_one_product": one / bl,
                     "speedup_vs_numpy": nu / bl, "max_abs_diff": diff})
        print(json.dumps({"n": n, "dim": dim, **rows[-1]}), flush=True)
    return {"n": n, "dim": dim, "rows": rows}


def main() -> int:
    p = results_file.parser(__doc__)
    p.add_argument("--out", default="benchmarks/results/flat_search.json")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 8, 16, 32, 64, 256])
    p.add_argument("--reps", type=int, default=10)
    a = p.parse_args()
    results_file.prepare(a.out)
    shapes = [(1087, 8192), (20000, 2048)]
    out = {"machine": {"cpus": os.cpu_count(), "cpu_model": cpu_model(), "platform": platform.platform(),
                       "omp_num_threads": os.environ.get("OMP_NUM_THREADS")},
           "results": [run(n, d, a.batches, a.reps) for n, d in shapes]}
    results_file.write(a.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
