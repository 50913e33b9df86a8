"""Evaluation metrics: curation accuracy (paper Table I), Kendall's W (paper appendix), and success rates'
Wilson intervals and Fisher's exact tests."""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np


def curation_accuracy(selected_pairs: Mapping[str, int], labels: Mapping[str, bool]) -> float:
    """Share of curated state-action pairs that come from successful trajectories.

    ``selected_pairs`` maps trajectory id -> number of its pairs in the curated set.
    """
    total = sum(selected_pairs.values())
    if total == 0:
        return float("nan")
    return sum(n for t, n in selected_pairs.items() if labels[t]) / total


def kendalls_w(rankings: Sequence[Sequence[str] | Mapping[str, float]]) -> float:
    """Kendall's coefficient of concordance of m rankings of the same n items.

    ``rankings[r]`` lists item ids best first (a strict order), or maps each id to its score (higher is
    better; equal scores -- NaN ones included, ranked last -- share their average rank, and W takes the
    tie correction). W = 12 S / (m^2 (n^3 - n) - m sum_r T_r), S = sum_i (R_i - mean R)^2 with R_i the
    rank sum of item i and T_r = sum (t^3 - t) over ranking r's groups of t tied items. 1 = identical
    rankings, ~0 = unrelated; NaN when undefined (one ranking, one item, every item tied everywhere).
    Breaking ties by id instead would make a scorer that ties every item look perfectly concordant.
    """
    m = len(rankings)
    if m < 2:
        return float("nan")
    items = sorted(rankings[0])
    if any(sorted(r) != items for r in rankings):
        raise ValueError("rankings must order the same items")
    n = len(items)
    if n < 2:  # (one item has one order: concordance is undefined, not a division by zero)
        return float("nan")
    ranks, ties = np.zeros((m, n)), 0.0
    for r, ranking in enumerate(rankings):
        if isinstance(ranking, Mapping):
            ranks[r], t = _average_ranks(np.array([ranking[i] for i in items], dtype=float))
            ties += t
        else:
            pos = {t: k + 1 for k, t in enumerate(ranking)}
            ranks[r] = [pos[i] for i in items]
    rsum = ranks.sum(0)
    s = float(((rsum - rsum.mean()) ** 2).sum())
    denom = m * m * (n ** 3 - n) - m * ties
    return 12 * s / denom if denom > 0 else float("nan")


def _average_ranks(scores: np.ndarray) -> tuple[np.ndarray, float]:
    """Ranks 1..n of ``scores``, highest first, ties (NaN with NaN) sharing their mean rank; and sum (t^3 - t)."""
    nan, idx = np.isnan(scores), np.arange(len(scores))
    real = idx[~nan][np.argsort(-scores[~nan], kind="stable")]
    order = np.concatenate([real, idx[nan]])  # highest first, NaN last
    ranks, ties, k = np.empty(len(scores)), 0.0, 0
    while k < len(order):
        j = k + 1
        while j < len(order) and (scores[order[j]] == scores[order[k]] or (nan[order[j]] and nan[order[k]])):
            j += 1
        ranks[order[k:j]] = (k + 1 + j) / 2  # mean of ranks k+1 .. j
        ties += (j - k) ** 3 - (j - k)
        k = j
    return ranks, ties


def mean_std(values: Sequence[float]) -> dict:
    v = np.asarray([x for x in values if x == x], dtype=float)
    if len(v) == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0, "values": list(values)}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=0)), "n": int(len(v)), "values": [float(x) for x in values]}


Z95 = 1.959963984540054  # the standard normal's 97.5th percentile


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate of ``k`` in ``n`` (95 % by default); (nan, nan) for n = 0."""
    if n <= 0:
        return float("nan"), float("nan")
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact(k1: int, n1: int, k2: int, n2: int) -> float:
    """Two-sided p of Fisher's exact test of k1/n1 vs k2/n2 successes: the probability, given the margins,
    of every table no likelier than the one seen (as scipy.stats.fisher_exact and R's fisher.test)."""
    total, succ = n1 + n2, k1 + k2
    lo, hi = max(0, succ - n2), min(succ, n1)

    def logp(x: int) -> float:  # hypergeometric: x successes in the first group
        return (_lcomb(n1, x) + _lcomb(n2, succ - x)) - _lcomb(total, succ)

    seen = logp(k1)
    tables = [logp(x) for x in range(lo, hi + 1)]
    return min(1.0, sum(math.exp(t) for t in tables if t <= seen + 1e-7))


def _lcomb(n: int, k: int) -> float:
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def pooled_success(per_seed: Sequence[Mapping], methods: Sequence[str], against: str = "qoq") -> dict:
    """Each method's rollouts pooled over the seeds: successes, episodes, the Wilson 95 % interval and
    Fisher's exact p against ``against`` (all from the same initialisations); {} without episode lists."""
    if not per_seed or any("episodes" not in r for r in per_seed):
        return {}
    counts = {m: (sum(sum(r["episodes"][m]) for r in per_seed), sum(len(r["episodes"][m]) for r in per_seed))
              for m in methods}
    k0, n0 = counts[against]
    return {m: {"successes": k, "episodes": n, "wilson95": list(wilson_interval(k, n)),
                "fisher_p_vs_" + against: None if m == against or not (n and n0) else fisher_exact(k, n, k0, n0)}
            for m, (k, n) in counts.items()}


def failed_kept_by_mode(per_seed: Sequence[Mapping], meta: Mapping[str, Mapping]) -> dict:
    """Per method, how many failed training demos of each failure mode it kept on each seed (a demo with
    any pair kept counts, for the pair-wise method too), from the seeds' ``kept_pairs`` and the recording's
    per-demo ``mode``; {} when either is missing (runs recorded before either was kept)."""
    if not meta or not per_seed or any("kept_pairs" not in r for r in per_seed):
        return {}
    modes = sorted({str(v.get("mode")) for v in meta.values() if v.get("mode") not in (None, "good")})
    out: dict = {}
    for m in per_seed[0]["kept_pairs"]:
        counts = {mode: [] for mode in modes}
        for r in per_seed:
            kept = [t for t, n in r["kept_pairs"].get(m, {}).items() if n > 0]
            for mode in modes:
                counts[mode].append(sum(meta.get(t, {}).get("mode") == mode for t in kept))
        out[m] = counts
    return out
