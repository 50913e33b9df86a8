"""Exact maximum inner product over a FAISS flat store by BLAS (the validation index's ``kind="flat"``
search and its accelerators' fallback); tuned in benchmarks/flat_search.py."""
from __future__ import annotations

import faiss
import numpy as np
import torch

FLAT_BLOCK_FLOATS = 1 << 24  # inner products computed per BLAS call in flat_max_ip (64 MB of float32)
FLAT_BLAS_BELOW = 64         # query batches this large and larger go to FAISS (its BLAS path is as fast)
FLAT_GEMV_ROWS = 3           # torch's q @ x.T with up to this many query rows costs what one query does
FLAT_GEMV_BELOW = 7          # batches smaller than this go through q @ x.T in groups of FLAT_GEMV_ROWS:
                             # 1.6-2.9x faster at 3-6 queries on 1087 x 8192; on 20000 x 2048 1.8x at 3 but
                             # 0.84-1.0x at 4-6 (benchmarks/flat_search.py, one_product_ms)


def flat_max_ip(index: faiss.IndexIDMap2, q: np.ndarray) -> np.ndarray:
    """Exact ``max_v <v, q>`` over an ``IndexIDMap2(IndexFlatIP)`` by BLAS on a zero-copy view of its
    vectors (call under the read lock: the view is valid only while nothing is added or removed).
    FAISS's own flat search handles small query batches one query at a time, streaming the whole
    set from memory per query (a batch of 8 costs 8 passes); here up to 3 queries share one pass
    (``q @ x.T``), and from ``FLAT_GEMV_BELOW`` on one sgemm (about 3 passes, flat in the batch
    size) answers the batch (benchmarks/flat_search.py). From ``FLAT_BLAS_BELOW`` queries on FAISS
    is as fast: it is used.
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
    g = FLAT_GEMV_ROWS
    for lo in range(0, n, step):
        x = xb[lo : lo + step]
        if len(q) < FLAT_GEMV_BELOW:  # groups of <= 3 query rows: each q @ x.T costs what one query does
            blk = torch.cat([(qt[i : i + g] @ x.T).amax(dim=1) for i in range(0, len(q), g)])
        else:                         # sgemm: from 3 rows up ~3x one pass, but flat to ~10 rows
            blk = (x @ qt.T).amax(dim=0)
        torch.maximum(best, blk, out=best)
    return best.numpy().astype(np.float64)
