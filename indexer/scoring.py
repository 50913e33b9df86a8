"""QoQ scores: pair scores (paper eq. 6), trajectory means, and top-N selection.

Pair score, positive set only:      score(s,a) = max_{v in V+} <v, g(s,a)>
With a negative set (failed rollouts, paper Section V-D):

    score(s,a) = w+ * max_{v in V+} <v, g>  -  w- * max_{u in V-} <u, g>,
    w+ = n+ / (n+ + n-),   w- = n- / (n+ + n-)

where n+ and n- are the numbers of *trajectories* in each validation set: each side is weighted
by the size of the set it comes from (a larger set gives a better-supported max).
``aggregate="mean"`` replaces each max by the averaged influence that max scoring replaces (the
ablation baseline: the sum of Section IV Step 1 in the normalised form of eq. 4): the inner product with the normalised gradient
of the whole set's loss, i.e. with the sum of the raw per-pair validation gradients, each pair
weighted by its gradient's norm (``ValidationIndex.mean_ip``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from .errors import EmptyIndex, InvalidInput
from .index import ValidationIndex

Aggregate = Literal["max", "mean"]


def set_weights(index: ValidationIndex) -> tuple[float, float]:
    n_pos, n_neg = index.n_trajectories("positive"), index.n_trajectories("negative")
    if n_pos == 0:
        raise EmptyIndex("the positive validation set is empty: add validation demonstrations first")
    if n_neg == 0:
        return 1.0, 0.0
    return n_pos / (n_pos + n_neg), n_neg / (n_pos + n_neg)


def check_aggregate(aggregate: object) -> None:
    if aggregate not in ("max", "mean"):
        raise InvalidInput(f"aggregate must be 'max' or 'mean', got {aggregate!r}")


def pair_scores(index: ValidationIndex, vectors: np.ndarray, aggregate: Aggregate = "max") -> np.ndarray:
    """Scores of ``vectors[N, dim]`` (unit gradient features) against the validation index."""
    check_aggregate(aggregate)
    agg = index.max_ip if aggregate == "max" else index.mean_ip
    w_pos, w_neg = set_weights(index)
    score = agg(vectors, "positive")
    if w_neg:
        score = w_pos * score - w_neg * agg(vectors, "negative")
    return score


@dataclass(frozen=True)
class TrajectoryScore:
    trajectory_id: str
    score: float
    n_pairs: int
    rank: int = 0
    selected: bool = False


def split_by_trajectory(values: np.ndarray, lengths: Sequence[int]) -> list[np.ndarray]:
    """Per-pair ``values`` of trajectories of ``lengths`` (their pairs concatenated in order), cut into
    each trajectory's part."""
    lengths = [int(n) for n in lengths]
    if len(values) != sum(lengths):
        raise InvalidInput(f"{len(values)} per-pair values for {sum(lengths)} pairs")
    return np.split(values, np.cumsum(lengths)[:-1]) if lengths else []


def trajectory_means(ids: Sequence[str], lengths: Sequence[int], scores: np.ndarray) -> list[tuple[str, float, int]]:
    """Mean pair score of each trajectory; ``scores`` are its pairs concatenated in order."""
    ends = np.cumsum(lengths)
    if len(scores) != (ends[-1] if len(ends) else 0):
        raise InvalidInput(f"{len(scores)} pair scores for {ends[-1] if len(ends) else 0} pairs")
    sums = np.add.reduceat(scores, np.r_[0, ends[:-1]]) if len(ends) else np.zeros(0)
    return [(t, float(s / n), int(n)) for t, s, n in zip(ids, sums, lengths)]


def default_budget(n_trajectories: int, successes: Sequence[bool | None] = ()) -> int:
    """The paper's default N: the number of successes when every trajectory is labelled, else half, and
    at least one of one or more (a server's first trajectory was ranked 1 of 1 and out of a budget of 0;
    an archive labelled all failed kept none)."""
    labels = [s for s in successes if s is not None]
    if labels and len(labels) == n_trajectories:
        return max(1, int(sum(labels)))
    return max(1, n_trajectories // 2) if n_trajectories else 0


def rank_key(trajectory_id: str, score: float) -> tuple[bool, float, str]:
    """The ranking's sort key: higher scores first, ties by id, NaN last (by id)."""
    return (True, 0.0, trajectory_id) if score != score else (False, -score, trajectory_id)


def rank_trajectories(means: Sequence[tuple[str, float, int]], budget: int) -> list[TrajectoryScore]:
    """Rank by score (rank 1 = best; ties broken by id for determinism) and mark the top ``budget``.
    NaN scores (nothing to score against) rank last, by id, and are never selected."""
    if budget < 0:
        raise InvalidInput(f"budget must be >= 0, got {budget}")
    order = sorted(means, key=lambda m: rank_key(m[0], m[1]))
    return [TrajectoryScore(t, s, n, r + 1, r < budget and s == s) for r, (t, s, n) in enumerate(order)]


def rank_of(means: Sequence[tuple[str, float, int]], trajectory_id: str, budget: int) -> TrajectoryScore | None:
    """``trajectory_id``'s entry of :func:`rank_trajectories` ``(means, budget)`` (None when it is not in
    ``means``), counted instead of sorting them all: a server's FinishTrajectory and GetTrajectory sorted every
    stored trajectory for one entry (0.8 s a call at 100k trajectories: a review)."""
    if budget < 0:
        raise InvalidInput(f"budget must be >= 0, got {budget}")
    me = next((m for m in means if m[0] == trajectory_id), None)
    if me is None:
        return None
    scores = np.fromiter((m[1] for m in means), np.float64, len(means))
    s = me[1]
    if s != s:  # NaN: after every number, then by id
        nan = np.isnan(scores)
        better = int((~nan).sum()) + sum(1 for j in np.flatnonzero(nan).tolist() if means[j][0] < trajectory_id)
    else:  # higher scores first, ties by id
        better = int((scores > s).sum()) + sum(1 for j in np.flatnonzero(scores == s).tolist()
                                               if means[j][0] < trajectory_id)
    return TrajectoryScore(trajectory_id, s, me[2], better + 1, better < budget and s == s)


def select_pairs(scores: np.ndarray, n_pairs: int) -> np.ndarray:
    """Pair-wise selection (the ablation): indices of the ``n_pairs`` highest-scoring pairs."""
    n_pairs = max(0, min(n_pairs, len(scores)))
    return np.sort(np.argsort(-scores, kind="stable")[:n_pairs])
