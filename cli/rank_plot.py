"""``qoq rank --plot FILE.png``: one figure of a ranking, to choose a budget by eye and to see where in a
demo its score fell: the trajectory scores by rank with the cut, their histogram (by label when the archive
has labels), and the per-step pair scores of the best and the worst few trajectories."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

LABEL_COLORS = ((True, "successful", "C2"), (False, "failed", "C3"), (None, "unlabelled", "C0"))


def rank_plot(path: str | Path, ranking: Sequence, pair_scores: np.ndarray, lengths: Sequence[int],
              ids: Sequence[str], labels: dict[str, bool | None], n_curves: int = 3) -> Path:
    """Write the figure to ``path`` (PNG; any suffix matplotlib knows); ``ranking`` is best first
    (``TrajectoryScore``), ``pair_scores`` concatenated in the order of ``ids`` / ``lengths``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qoq.indexer.scoring import split_by_trajectory

    path = Path(path)
    kept = sum(r.selected for r in ranking)
    score = np.array([r.score for r in ranking], dtype=np.float64)
    fig, (a, h, c) = plt.subplots(1, 3, figsize=(16, 4.5))

    x = np.arange(1, len(ranking) + 1)
    for lab, name, color in LABEL_COLORS:
        m = np.array([labels.get(r.trajectory_id) is lab for r in ranking], dtype=bool)
        if m.any():
            a.scatter(x[m], score[m], s=12 if len(ranking) < 500 else 4, color=color, label=f"{name} ({int(m.sum())})")
    if 0 < kept < len(ranking):
        a.axvline(kept + 0.5, color="k", ls=":", label=f"budget: keep {kept}")
    a.set_xlabel("rank (1 = best)")
    a.set_ylabel("trajectory score (mean of pair scores)")
    a.set_title(f"{len(ranking)} trajectories by rank")
    a.legend(fontsize=8)

    finite = score[np.isfinite(score)]
    bins = np.linspace(finite.min(), finite.max(), 30) if finite.size and finite.min() < finite.max() else 10
    for lab, name, color in LABEL_COLORS:
        vals = [r.score for r in ranking if labels.get(r.trajectory_id) is lab and np.isfinite(r.score)]
        if vals:
            h.hist(vals, bins, alpha=0.6, color=color, label=name)
    if 0 < kept < len(ranking):
        h.axvline(ranking[kept - 1].score, color="k", ls=":", label="lowest kept")
    h.set_xlabel("trajectory score")
    h.set_ylabel("trajectories")
    h.set_title("Score distribution")
    h.legend(fontsize=8)

    per = dict(zip(ids, split_by_trajectory(pair_scores, lengths)))
    n = min(n_curves, len(ranking) // 2) or min(1, len(ranking))
    picks = [(r, "C2", "best") for r in ranking[:n]] + [(r, "C3", "worst") for r in ranking[len(ranking) - n:]
                                                      if len(ranking) > n]
    for i, (r, color, which) in enumerate(picks):
        s = np.asarray(per[r.trajectory_id], dtype=np.float64)
        c.plot(s, color=color, alpha=0.25)
        c.plot(np.cumsum(s) / np.arange(1, len(s) + 1), color=color, alpha=0.9,
               label=f"{which}: #{r.rank} {r.trajectory_id}"[:40])
    c.set_xlabel("step")
    c.set_ylabel("pair score (faint) / running mean")
    c.set_title(f"The {n} best and {n} worst trajectories" if len(ranking) > n else "Per-step scores")
    c.legend(fontsize=7)

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
