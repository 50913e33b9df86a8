"""In-memory state of the live scorer: per-pair results, open trajectories, queued items, growable arrays."""
from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from qoq.indexer.history import StreamWindow


@dataclass(frozen=True)
class PairResult:
    trajectory_id: str
    step: int
    score: float
    running_mean: float
    n_pairs: int
    duplicate: bool = False
    pos_max: float = 0.0
    neg_max: float = 0.0


@dataclass
class _Traj:
    id: str
    history: int
    code: int | None = None          # position in the store's trajectory list (set at first commit)
    next_step: int = 0               # next step accepted into the queue
    staged: int = 0                  # next step the batcher featurizes (>= n: staged, not yet committed)
    rows: list[int] = field(default_factory=list)  # committed store rows, in step order
    total: float = 0.0
    finished: bool = False
    window: StreamWindow | None = None

    @property
    def n(self) -> int:
        return len(self.rows)


@dataclass
class _Item:
    traj: _Traj
    step: int
    obs: np.ndarray | None
    action: np.ndarray | None
    future: Future
    duplicate: bool = False


class _Grow:
    """A numpy array with amortised appends along axis 0."""

    def __init__(self, data: np.ndarray) -> None:
        self.n = len(data)
        self.buf = np.array(data)

    def extend(self, rows: np.ndarray) -> None:
        if self.n + len(rows) > len(self.buf):
            new = np.empty((max(2 * len(self.buf), self.n + len(rows), 1024), *self.buf.shape[1:]), self.buf.dtype)
            new[: self.n] = self.buf[: self.n]
            self.buf = new
        self.buf[self.n : self.n + len(rows)] = rows
        self.n += len(rows)

    @property
    def data(self) -> np.ndarray:
        return self.buf[: self.n]
