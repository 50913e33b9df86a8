"""In-memory state of the live scorer: per-pair results, open trajectories, queued items, growable arrays."""
from __future__ import annotations

import math
import time
from array import array
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np

from qoq.indexer.history import StreamWindow

from .pages import populate_in_background, reserve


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
    finished: bool = False           # a FinishTrajectory is stored
    closing: int = 0                 # finishes/discards waiting for its queued pairs: it takes no new steps
    discarding: int = 0              # of them, discards (what a refused new step is told)
    discarded: bool = False          # DiscardTrajectory: out of the ranking and counts, takes no pairs
    window: StreamWindow | None = None
    context: np.ndarray | None = None  # observations before step 0 (Pair.context; server/contexts.py)
    context_read: bool = False       # ``context`` is known (else read it from the store when needed)
    pending: dict[int, "_Item"] = field(default_factory=dict)  # queued new steps, until stored (resends check them)
    digests: array = field(default_factory=lambda: array("Q"))  # pair_digests of the stored steps, in step order
    #   (appended under the stored pairs' lock, read under the queue's alone: a resend is checked without waiting)
    station: str = ""                # the station that sent its first pair (TrajectoryScore.station; '' unknown)
    last_pair_at: float = field(default_factory=time.monotonic)  # when its last pair was stored (or it was opened,
    #   or loaded by this server): an open trajectory's idle time (TrajectoryScore.idle_s)

    @property
    def n(self) -> int:
        return len(self.rows)

    def idle_s(self, now: float) -> float | None:
        """Seconds since its last stored pair at ``now`` (monotonic): 0 while pairs of it are queued, None once
        finished or discarded (TrajectoryScore.idle_s; DiscardTrajectory's if_idle_over_s)."""
        if self.finished or self.discarded:
            return None
        return 0.0 if self.next_step > self.n else max(0.0, now - self.last_pair_at)


@dataclass
class _Item:
    traj: _Traj
    step: int
    obs: np.ndarray | None
    action: np.ndarray | None
    future: Future
    duplicate: bool = False


_DIGEST_SEED = 0x5157_5157  # fixed: digests are recomputed from the stored rows at every start
_MULTIPLIERS: dict[int, np.ndarray] = {}  # row width -> its multipliers


def pair_digests(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
    """A 64-bit digest of each row's exact obs and action bits (``uint64[n]``), to tell a resend of a
    stored step (the same bits) from another pair sent under the same (trajectory id, step) without
    reading the store: a sum of the 32-bit words times fixed odd 64-bit multipliers, modulo 2**64."""
    o = np.ascontiguousarray(obs, np.float32).reshape(len(obs), -1).view(np.uint32)
    a = np.ascontiguousarray(action, np.float32).reshape(len(action), -1).view(np.uint32)
    words = np.concatenate([o, a], axis=1).astype(np.uint64)
    mult = _MULTIPLIERS.get(words.shape[1])
    if mult is None:
        mult = _MULTIPLIERS[words.shape[1]] = (np.random.default_rng(_DIGEST_SEED).integers(
            0, 2**63, words.shape[1], dtype=np.uint64) * np.uint64(2) + np.uint64(1))
    return (words * mult).sum(axis=1, dtype=np.uint64)  # (uint64 arithmetic wraps: modulo 2**64)


class _Grow:
    """A numpy array with amortised appends along axis 0 and no long pause when it grows.

    Growing doubles the buffer, but the rows already stored move to the new buffer a few at a time:
    each later ``extend`` copies at least twice as many old rows as it appends (and at least
    ``MIGRATE_ROWS``), so the move is done before the next doubling and no single append copies the
    whole array (at 8,192 float32 per row, 100k stored pairs would be a 3 GB copy under the server's
    lock). Pages are faulted in by background threads (server/pages.py) before the appends and the
    move reach them, so neither takes first-touch page faults on the caller's thread: the current
    buffer ~``AHEAD_BYTES`` past the last row, and the next buffer -- allocated once the current one
    is half full and no move is under way -- over the rows the move will fill plus ``AHEAD_BYTES``
    (resident memory stays near what the rows need, not the buffers' capacity). Reading
    ``buf``/``data`` finishes any move first: reads see one contiguous array. Arrays of large rows
    (the stored vectors) start in one buffer of reserved address space sized for the largest store
    (server/pages.py ``reserve``), so they never double or move at all; only where that is refused
    do they grow as above."""

    MIGRATE_ROWS = 64
    AHEAD_BYTES = 64 << 20
    RESERVE_BYTES = 1 << 38        # address space reserved for arrays of large rows (see pages.reserve)
    RESERVE_MIN_ROW_BYTES = 1024   # rows smaller than this grow by doubling (a few bytes per pair)

    def __init__(self, data: np.ndarray) -> None:
        data = np.asarray(data)
        self.n = len(data)
        row = data.itemsize * math.prod(data.shape[1:])
        big = None
        if row >= self.RESERVE_MIN_ROW_BYTES:  # one reserved buffer: appends never move rows
            big = reserve(max(2 * self.n, self.RESERVE_BYTES // row), data.shape[1:], data.dtype)
        if big is not None:
            big[: self.n] = data  # (the loaded rows are copied once, straight into it)
            self._buf = big
        else:
            self._buf = np.array(data)
        self._old: np.ndarray | None = None  # previous buffer while its rows [moved, len(old)) move over
        self._moved = 0
        self._next: np.ndarray | None = None  # the buffer to grow into, being faulted in
        self._ahead = max(1, self.AHEAD_BYTES // max(1, row))  # rows kept faulted in past the last one
        self._faulted = self.n      # rows [0, _faulted) of _buf are faulted in (or being)
        self._next_faulted = 0
        self._prepare()

    def _empty(self, need: int) -> np.ndarray:
        return np.empty((max(2 * len(self._buf), need, 1024), *self._buf.shape[1:]), self._buf.dtype)

    def _prepare(self) -> None:
        if self._next is None and self._old is None and 2 * self.n >= len(self._buf):
            self._next = self._empty(self.n + 1)
            self._next_faulted = min(len(self._next), len(self._buf) + self._ahead)
            populate_in_background(self._next[: self._next_faulted])
        if self._faulted < min(len(self._buf), self.n + self._ahead // 2):
            hi = min(len(self._buf), self._faulted + self._ahead)
            populate_in_background(self._buf[self._faulted : hi])
            self._faulted = hi

    def reserve(self, k: int) -> None:
        """Room for ``k`` more rows now, so that the next ``extend`` of up to ``k`` rows allocates no buffer."""
        need = self.n + k
        if need > len(self._buf):
            self._finish()  # (only if appends outran the move: a batch larger than the array)
            new = self._next if self._next is not None and len(self._next) >= need else self._empty(need)
            self._faulted = self._next_faulted if new is self._next else 0
            self._old, self._moved, self._next = self._buf[: self.n], 0, None
            self._buf = new

    def extend(self, rows: np.ndarray) -> None:
        need = self.n + len(rows)
        self.reserve(len(rows))
        self._buf[self.n : need] = rows
        self.n = need
        if self._old is not None:
            self._move(max(2 * len(rows), self.MIGRATE_ROWS))
        self._prepare()

    def _move(self, count: int) -> None:
        old = self._old
        hi = min(len(old), self._moved + count)
        self._buf[self._moved : hi] = old[self._moved : hi]
        self._moved = hi
        if hi == len(old):
            self._old = None

    def _finish(self) -> None:
        if self._old is not None:
            self._move(len(self._old))

    @property
    def buf(self) -> np.ndarray:
        self._finish()
        return self._buf

    @property
    def data(self) -> np.ndarray:
        return self.buf[: self.n]
