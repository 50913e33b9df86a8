"""Incremental pair scores for a live store of featurized pairs.

Every stored pair keeps the two halves of its score separately,

    pos_max = max_{v in V+} <v, g>        neg_max = max_{u in V-} <u, g>   (-inf when V- is empty)

so that validation updates never need gradients again:

* adding validation vectors ``new[M, dim]`` to a set is one matrix product ``stored @ new.T`` and an
  elementwise max (:func:`update_after_add`);
* removing a validation trajectory recomputes that set's max from the stored vectors against the
  index (:func:`recompute`);
* the score is combined with :func:`qoq.indexer.scoring.set_weights` exactly as
  :func:`qoq.indexer.scoring.pair_scores` does (:func:`combine`), so ``combine(*maxes(index, g))``
  equals ``pair_scores(index, g)``. The weights depend on the trajectory counts of both sets, which
  is why max+ and max- are kept apart.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from .errors import InvalidInput
from .index import SETS, ValidationIndex
from .scoring import set_weights


def _set_max(index: ValidationIndex, vectors: np.ndarray, which: str) -> np.ndarray:
    if len(vectors) == 0:
        return np.zeros(0, np.float64)
    if index.size(which) == 0:
        return np.full(len(vectors), -np.inf)
    return index.max_ip(vectors, which)


def maxes(index: ValidationIndex, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pos_max, neg_max)`` of ``vectors[N, dim]``; a set with no vectors gives ``-inf``."""
    return _set_max(index, vectors, "positive"), _set_max(index, vectors, "negative")


def combine(index: ValidationIndex, pos_max: np.ndarray, neg_max: np.ndarray) -> np.ndarray:
    """Pair scores from the two maxes with the index's current set weights (as ``pair_scores``)."""
    w_pos, w_neg = set_weights(index)
    score = np.asarray(pos_max, dtype=np.float64)
    if w_neg:
        score = w_pos * score - w_neg * np.asarray(neg_max, dtype=np.float64)
    return score


def update_after_add(pos_max: np.ndarray, neg_max: np.ndarray, stored_vectors: np.ndarray,
                     new_vectors: np.ndarray, which: str, rows_per_product: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """New ``(pos_max, neg_max)`` after ``new_vectors`` joined set ``which``: one product
    ``stored @ new.T`` and an elementwise max. Inputs are not modified."""
    if which not in SETS:
        raise InvalidInput(f"validation set must be one of {SETS}, got {which!r}")
    stored = np.ascontiguousarray(stored_vectors, dtype=np.float32)
    new = np.ascontiguousarray(new_vectors, dtype=np.float32)
    if len(stored) != len(pos_max) or len(stored) != len(neg_max):
        raise InvalidInput(f"{len(stored)} stored vectors but {len(pos_max)}/{len(neg_max)} maxes")
    if new.ndim != 2 or (len(stored) and new.shape[1] != stored.shape[1]):
        raise InvalidInput(f"new validation vectors must be [M, {stored.shape[1] if stored.ndim == 2 else '?'}], got {new.shape}")
    pos, neg = np.array(pos_max, dtype=np.float64), np.array(neg_max, dtype=np.float64)
    if len(stored) == 0 or len(new) == 0:
        return pos, neg
    target = pos if which == "positive" else neg
    step = rows_per_product or max(1, (256 << 20) // (4 * max(1, len(new))))  # ~256 MB of inner products at a time
    for lo in range(0, len(stored), step):
        m = (stored[lo : lo + step] @ new.T).max(axis=1).astype(np.float64)
        np.maximum(target[lo : lo + step], m, out=target[lo : lo + step])
    return pos, neg


def recompute(stored_vectors: np.ndarray, index: ValidationIndex, which: Sequence[str] = SETS,
              pos_max: np.ndarray | None = None, neg_max: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Recompute the maxes of set(s) ``which`` from the stored vectors (after a removal); the
    other set's max is taken from ``pos_max``/``neg_max`` when given."""
    which = (which,) if isinstance(which, str) else tuple(which)
    n = len(stored_vectors)
    pos = _set_max(index, stored_vectors, "positive") if "positive" in which or pos_max is None else np.array(pos_max, np.float64)
    neg = _set_max(index, stored_vectors, "negative") if "negative" in which or neg_max is None else np.array(neg_max, np.float64)
    if len(pos) != n or len(neg) != n:
        raise InvalidInput(f"{n} stored vectors but {len(pos)}/{len(neg)} maxes")
    return pos, neg


def trajectory_sums(codes: np.ndarray, scores: np.ndarray, n_trajectories: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-trajectory (sum of scores, pair count) of pairs labelled by integer ``codes``."""
    codes = np.asarray(codes, dtype=np.int64)
    sums = np.bincount(codes, weights=np.asarray(scores, np.float64), minlength=n_trajectories)
    counts = np.bincount(codes, minlength=n_trajectories)
    return sums.astype(np.float64), counts.astype(np.int64)
