"""``qoq rank --plot FILE.png``: one figure of a ranking, to choose a budget by eye and to see where in a
demo its score fell: the trajectory scores by rank with the cut, their histogram (by label when the archive
has labels), and the per-step pair scores of the best and the worst few trajectories."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

LABEL_COLORS = ((True, "successful", "C2"), (False, "failed", "C3"), (None, "unlabelled", "C0"))
LABEL_NAMES = {lab: name for lab, name, _ in LABEL_COLORS}
MARK = "qoq rank --plot"  # in every figure's metadata: an existing file is replaced only when it holds it


def _label(v) -> bool | None:
    return None if v is None else bool(v)


def check_plot_path(path: str | Path) -> None:
    """Refuse, before any work, a ``--plot`` path whose existing file is not a figure QoQ drew."""
    from qoq.indexer.errors import InvalidInput

    p = Path(path)
    if p.suffix.lower() not in (".png", ".pdf", ".svg"):
        raise InvalidInput(f"--plot {path}: the figure's path must end in .png, .pdf or .svg")
    if p.is_file() and not _drawn_by_qoq(p):
        raise InvalidInput(f"--plot {path} exists and is not a figure qoq rank drew: choose another path")


def _drawn_by_qoq(p: Path) -> bool:
    """The mark in the figure's metadata: near its start (PNG's text chunks, SVG's metadata) or end (PDF's Info)."""
    with open(p, "rb") as f:
        head = f.read(1 << 16)
        f.seek(max(0, p.stat().st_size - (1 << 16)))
        return MARK.encode() in head or MARK.encode() in f.read()


def rank_plot(path: str | Path, ranking: Sequence, pair_scores: np.ndarray, lengths: Sequence[int],
              ids: Sequence[str], labels: dict[str, bool | None], n_curves: int = 3) -> Path:
    """Write the figure to ``path`` (.png, .pdf or .svg; temp file + rename); ``ranking`` is best first
    (``TrajectoryScore``), ``pair_scores`` concatenated in the order of ``ids`` / ``lengths``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qoq.indexer.files import atomic_path

    path = Path(path)
    meta = {"Software": MARK} if path.suffix.lower() == ".png" else {"Creator": MARK}
    with plt.rc_context({"text.parse_math": False}):  # (an id holding "$" was read as TeX: savefig raised)
        fig = _figure(plt, ranking, pair_scores, lengths, ids, labels, n_curves)
        try:
            with atomic_path(path, make_parent=True, keep_suffix=True) as tmp:  # (the suffix: matplotlib's format)
                fig.savefig(tmp, dpi=110, metadata=meta)
        finally:
            plt.close(fig)
    return path


def _figure(plt, ranking: Sequence, pair_scores: np.ndarray, lengths: Sequence[int], ids: Sequence[str],
            labels: dict[str, bool | None], n_curves: int):
    from qoq.indexer.scoring import split_by_trajectory

    kept = sum(r.selected for r in ranking)
    score = np.array([r.score for r in ranking], dtype=np.float64)
    finite_mask = np.isfinite(score)
    fig, (a, h, c) = plt.subplots(1, 3, figsize=(16, 4.5))

    x = np.arange(1, len(ranking) + 1)
    lab_of = [_label(labels.get(r.trajectory_id)) for r in ranking]
    for lab, name, color in LABEL_COLORS:
        m = np.array([v is lab for v in lab_of], dtype=bool) & finite_mask
        if m.any():
            a.scatter(x[m], score[m], s=12 if len(ranking) < 500 else 4, color=color, label=f"{name} ({int(m.sum())})")
    if not finite_mask.all():
        a.plot([], [], " ", label=f"not drawn: {int((~finite_mask).sum())} without a finite score")
    if 0 < kept < len(ranking):
        a.axvline(kept + 0.5, color="k", ls=":", label=f"budget: keep {kept}")
    a.set_xlabel("rank (1 = best)")
    a.set_ylabel("trajectory score (mean of pair scores)")
    a.set_title(f"{len(ranking)} trajectories by rank")
    a.legend(fontsize=8)

    finite = score[finite_mask]
    bins = np.linspace(finite.min(), finite.max(), 30) if finite.size and finite.min() < finite.max() else 10
    for lab, name, color in LABEL_COLORS:
        vals = [r.score for r, v in zip(ranking, lab_of) if v is lab and np.isfinite(r.score)]
        if vals:
            h.hist(vals, bins, alpha=0.6, color=color, label=name)
    if 0 < kept < len(ranking) and np.isfinite(ranking[kept - 1].score):
        h.axvline(ranking[kept - 1].score, color="k", ls=":", label="lowest kept")
    h.set_xlabel("trajectory score")
    h.set_ylabel("trajectories")
    h.set_title("Score distribution")
    h.legend(fontsize=8)

    per = dict(zip(ids, split_by_trajectory(pair_scores, lengths)))
    scored = [r for r in ranking if np.isfinite(r.score)]  # (best first; a NaN one ranked last is no "worst")
    n = min(n_curves, len(scored) // 2) or min(1, len(scored))
    picks = [(r, "C0", "best") for r in scored[:n]] + [(r, "C1", "worst") for r in scored[len(scored) - n:]
                                                     if len(scored) > n]
    for r, color, which in picks:  # (colours apart from the labels': a failed demo may rank best)
        s = np.asarray(per[r.trajectory_id], dtype=np.float64)
        tid = r.trajectory_id if len(r.trajectory_id) <= 28 else "..." + r.trajectory_id[-25:]
        c.plot(s, color=color, alpha=0.2)
        c.plot(np.cumsum(s) / np.arange(1, len(s) + 1), color=color, alpha=0.9,
               label=f"{which}: #{r.rank} {tid} ({LABEL_NAMES[_label(labels.get(r.trajectory_id))]})")
    c.set_xlabel("step")
    c.set_ylabel("pair score (faint) / running mean")
    c.set_title(f"The {n} best and {n} worst trajectories" if len(scored) > n else "Per-step scores")
    if picks:
        c.legend(fontsize=7)
    fig.tight_layout()
    return fig
