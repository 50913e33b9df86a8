"""Exact maximum inner product over a FAISS flat store by BLAS (the validation index's ``kind="flat"``
search and its accelerators' fallback); tuned in benchmarks/flat_search.py."""
from __future__ import annotations

import math
import time

import faiss
import numpy as np
import torch

FLAT_BLOCK_FLOATS = 1 << 24  # inner products computed per BLAS call in flat_max_ip (64 MB of float32)
FLAT_BLAS_BELOW = 64         # query batches this large and larger go to FAISS (its BLAS path is as fast)
FLAT_GEMV_ROWS = 3           # q @ x.T with up to this many query rows may cost what one query does ...
FLAT_GEMV_BELOW = 7          # ... so batches under 7 may go through it in groups of FLAT_GEMV_ROWS. Whether
                             # that beats one sgemm depends on the CPU's BLAS: 1.6-2.9x faster at 3-6 queries
                             # on 1087 x 8192 on the first VM, 0.55-0.6x at 4-6 on an AMD EPYC VM (one sgemm
                             # there costs less at 4 queries than at 3). So it is measured: see _grouped_wins.
TUNE_MIN_FLOATS = 1 << 20    # smaller sets are too quick to time reliably: the grouped path is taken
RETUNE_CALLS = 1000          # a plan is timed again after this many calls (one timing may have been noisy)

_plan: dict[tuple[int, int], bool] = {}  # (batch size, log2 of the set's floats) -> grouped is faster here
_calls: dict[tuple[int, int], int] = {}


def _grouped(qt: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    g = FLAT_GEMV_ROWS
    return torch.cat([(qt[i : i + g] @ x.T).amax(dim=1) for i in range(0, len(qt), g)])


def _one_product(qt: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return (x @ qt.T).amax(dim=0)


def _grouped_wins(qt: torch.Tensor, xb: torch.Tensor) -> bool:
    """Whether groups of 3 query rows beat one sgemm for this batch size on this machine: timed per
    (batch size, set size within 2x) on the first block of the real set, best of 2 alternating runs of
    each, at the first call and every ``RETUNE_CALLS`` calls after (a timing taken while other threads
    ran may have picked the slower one). Both give the same maxima up to float rounding; only the time
    differs."""
    b, floats = len(qt), xb.shape[0] * xb.shape[1]
    if b <= 1 or floats < TUNE_MIN_FLOATS:
        return True
    key = (b, int(math.log2(floats)))
    won, calls = _plan.get(key), _calls.get(key, 0) + 1
    _calls[key] = calls
    if won is None or calls % RETUNE_CALLS == 0:
        x = xb[: max(1, FLAT_BLOCK_FLOATS // b)]
        t = {_grouped: math.inf, _one_product: math.inf}
        for _ in range(2):
            for fn in t:
                t0 = time.perf_counter()
                fn(qt, x)
                t[fn] = min(t[fn], time.perf_counter() - t0)
        won = _plan[key] = t[_grouped] <= t[_one_product]
    return won


def flat_max_ip(index: faiss.IndexIDMap2, q: np.ndarray) -> np.ndarray:
    """Exact ``max_v <v, q>`` over an ``IndexIDMap2(IndexFlatIP)`` by BLAS on a zero-copy view of its
    vectors (call under the read lock: the view is valid only while nothing is added or removed).
    FAISS's own flat search handles small query batches one query at a time, streaming the whole
    set from memory per query (a batch of 8 costs 8 passes); here a batch under ``FLAT_GEMV_BELOW``
    goes through groups of up to 3 queries sharing one pass (``q @ x.T``) or one sgemm, whichever this
    machine runs faster (:func:`_grouped_wins`), and larger ones through one sgemm (about 3 passes, flat
    in the batch size) (benchmarks/flat_search.py). From ``FLAT_BLAS_BELOW`` queries on FAISS is as
    fast: it is used.
    The same numbers as ``index.search(q, 1)`` up to float rounding (tests/test_index_types.py)."""
    if len(q) == 0:
        return np.zeros(0, np.float64)
    if len(q) >= FLAT_BLAS_BELOW:
        return index.search(q, 1)[0][:, 0].astype(np.float64)
    flat = faiss.downcast_index(index.index)
    n, d = flat.ntotal, flat.d
    xb = torch.from_numpy(faiss.rev_swig_ptr(flat.get_xb(), n * d).reshape(n, d))
    qt = torch.from_numpy(q if q.flags.writeable else q.copy())  # (torch warns on read-only arrays)
    best = torch.full((len(q),), -torch.inf)
    step = max(1, FLAT_BLOCK_FLOATS // max(1, len(q)))
    product = _grouped if len(q) < FLAT_GEMV_BELOW and _grouped_wins(qt, xb) else _one_product
    for lo in range(0, n, step):
        torch.maximum(best, product(qt, xb[lo : lo + step]), out=best)
    return best.numpy().astype(np.float64)
