"""Where along a demonstration do good and bad demos' pair scores part? Pair scores by phase of the
demo (the scripted expert records when the gripper closes and opens) and by failure mode.

Phases: ``reach`` (steps before the grasp), ``carry`` (grasp to release) and ``after release``.
A demo without a grasp is all ``reach``; one that never releases has no ``after release``.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from qoq.indexer.scoring import split_by_trajectory
from qoq.indexer.trajectory import Trajectory

PHASES = ("reach", "carry", "after release")


def _bounds(meta: Mapping, n: int) -> tuple[int, int, int, int]:
    g, r = meta.get("grasp_step"), meta.get("release_step")
    g = n if g is None else min(max(0, int(g)), n)
    r = n if r is None else min(max(g, int(r)), n)
    return 0, g, r, n


def _split(train: Sequence[Trajectory], scores: np.ndarray) -> list[np.ndarray]:
    return split_by_trajectory(np.asarray(scores, np.float64), [len(t) for t in train])


def by_phase(train: Sequence[Trajectory], scores: np.ndarray, meta: Mapping[str, Mapping]) -> dict:
    """``{mode: {phase: {"mean_score", "pairs", "share"}, "trajectory_mean": m}}``: the mean pair
    score in each phase over all of that mode's demos, how many pairs the phase holds and its
    share of the mode's pairs; ``trajectory_mean`` is the mean QoQ trajectory score of the mode."""
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, np.ndarray] = {}
    traj_means: dict[str, list[float]] = {}
    for t, s in zip(train, _split(train, scores)):
        m = meta[t.trajectory_id]
        mode = m["mode"]
        b = _bounds(m, len(t))
        sums.setdefault(mode, np.zeros(len(PHASES)))
        counts.setdefault(mode, np.zeros(len(PHASES), np.int64))
        for i in range(len(PHASES)):
            sums[mode][i] += s[b[i] : b[i + 1]].sum()
            counts[mode][i] += b[i + 1] - b[i]
        traj_means.setdefault(mode, []).append(float(s.mean()))
    out: dict = {}
    for mode in sorted(sums):
        total = int(counts[mode].sum())
        out[mode] = {ph: {"mean_score": float(sums[mode][i] / counts[mode][i]) if counts[mode][i] else None,
                          "pairs": int(counts[mode][i]), "share": float(counts[mode][i] / total)}
                     for i, ph in enumerate(PHASES)}
        out[mode]["trajectory_mean"] = float(np.mean(traj_means[mode]))
    return out


def phase_table(phases: dict) -> list[str]:
    """Markdown rows: mean pair score (and share of the mode's pairs) by phase, for each mode."""
    lines = ["| mode | mean trajectory score | " + " | ".join(f"{p}: mean pair score (share of pairs)" for p in PHASES) + " |",
             "|---|---|" + "---|" * len(PHASES)]
    for mode, v in phases.items():
        cells = [f"{v[p]['mean_score']:.3f} ({100 * v[p]['share']:.0f} %)" if v[p]["mean_score"] is not None else "-"
                 for p in PHASES]
        lines.append(f"| {mode} | {v['trajectory_mean']:.3f} | " + " | ".join(cells) + " |")
    return lines


def phase_plot(path: Path, train: Sequence[Trajectory], scores: np.ndarray, meta: Mapping[str, Mapping],
               window: int = 60) -> None:
    """Mean pair score by step relative to the grasp (left) and to the release (right), one line per
    failure mode, with the spread between the 25th and 75th percentiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_mode: dict[str, list[tuple[np.ndarray, int, int]]] = {}
    for t, s in zip(train, _split(train, scores)):
        m = meta[t.trajectory_id]
        _, g, r, _ = _bounds(m, len(t))
        per_mode.setdefault(m["mode"], []).append((s, g, r))
    offsets = np.arange(-window, window + 1)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    colors = {"good": "C2", "toss": "C3", "drop": "C1", "wrong_bin": "C4"}
    for ax, which, label in ((axes[0], 1, "grasp"), (axes[1], 2, "release")):
        for i, (mode, rows) in enumerate(sorted(per_mode.items())):
            grid = np.full((len(rows), len(offsets)), np.nan)
            for j, (s, g, r) in enumerate(rows):
                anchor = (g, r)[which - 1]
                if anchor >= len(s):  # never grasped / never released
                    continue
                idx = anchor + offsets
                ok = (idx >= 0) & (idx < len(s))
                grid[j, ok] = s[idx[ok]]
            seen = (~np.isnan(grid)).sum(0) >= max(1, len(rows) // 4)  # where enough demos have a step (a mode
            # of one demo is drawn too: its line alone, the band collapsing onto it)
            if not seen.any():
                continue
            with warnings.catch_warnings():  # columns no demo reaches are all-NaN (not plotted)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(grid, 0)
                lo, hi = np.nanpercentile(grid, 25, 0), np.nanpercentile(grid, 75, 0)
            c = colors.get(mode, f"C{i + 5}")
            ax.plot(offsets[seen], mean[seen], color=c, label=f"{mode} ({len(rows)})")
            ax.fill_between(offsets[seen], lo[seen], hi[seen], color=c, alpha=0.15)
        ax.axvline(0, color="k", ls=":")
        ax.set_xlabel(f"steps from the {label}")
        ax.set_title(f"pair scores aligned at the {label}")
    axes[0].set_ylabel("QoQ pair score (mean; band: 25-75 %)")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
