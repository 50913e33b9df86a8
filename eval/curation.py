"""Curated training sets: what each method keeps, as trajectories plus optional pair masks."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from qoq.indexer.engine import Engine
from qoq.indexer.scoring import select_pairs, split_by_trajectory
from qoq.indexer.trajectory import Trajectory

from .metrics import curation_accuracy


@dataclass
class Curated:
    method: str
    trajectories: list[Trajectory]
    pair_masks: list[np.ndarray] | None = None  # pair-wise curation only

    def pairs_per_trajectory(self) -> dict[str, int]:
        if self.pair_masks is None:
            return {t.trajectory_id: len(t) for t in self.trajectories}
        return {t.trajectory_id: int(m.sum()) for t, m in zip(self.trajectories, self.pair_masks)}

    @property
    def n_pairs(self) -> int:
        return sum(self.pairs_per_trajectory().values())

    def accuracy(self, labels: dict[str, bool]) -> float:
        return curation_accuracy(self.pairs_per_trajectory(), labels)


def by_trajectory(method: str, train: Sequence[Trajectory], pair_scores: np.ndarray,
                  budget: int) -> tuple[Curated, dict[str, float]]:
    """Top-``budget`` trajectories by mean pair score (QoQ's step 2). Also returns the full ranking,
    id -> trajectory score, best first (ties in rank order by id; Kendall's W takes them as ties)."""
    ranking = Engine.ranking(train, pair_scores, budget)
    keep = {r.trajectory_id for r in ranking if r.selected}
    return Curated(method, [t for t in train if t.trajectory_id in keep]), {r.trajectory_id: r.score for r in ranking}


def by_pair(method: str, train: Sequence[Trajectory], pair_scores: np.ndarray, n_pairs: int) -> Curated:
    """Top-``n_pairs`` state-action pairs wherever they are (pair-wise curation)."""
    chosen = np.zeros(len(pair_scores), dtype=bool)
    chosen[select_pairs(pair_scores, n_pairs)] = True
    masks = split_by_trajectory(chosen, [len(t) for t in train])
    kept = [(t, m) for t, m in zip(train, masks) if m.any()]
    return Curated(method, [t for t, _ in kept], [m for _, m in kept])


def random_trajectories(train: Sequence[Trajectory], budget: int, seed: int) -> Curated:
    idx = np.random.default_rng([seed, 7]).permutation(len(train))[:budget]
    return Curated("random", [train[i] for i in sorted(idx)])


def oracle_trajectories(train: Sequence[Trajectory], labels: dict[str, bool], budget: int, seed: int) -> Curated:
    """The demos the simulator labels successful, at most ``budget`` of them (a seeded choice when there
    are more): what a filter that knew the labels would keep. A reference for the methods, not one of them
    (no method sees the labels); its success rate is what perfect curation at this budget would give."""
    good = [i for i, t in enumerate(train) if labels[t.trajectory_id]]
    if len(good) > budget:
        good = sorted(np.random.default_rng([seed, 11]).choice(good, budget, replace=False).tolist())
    return Curated("oracle", [train[i] for i in good])


def pair_budget(train: Sequence[Trajectory], budget: int) -> int:
    """The pair count matching a trajectory budget: the same share of all pairs."""
    total = sum(len(t) for t in train)
    return int(round(total * budget / len(train)))
