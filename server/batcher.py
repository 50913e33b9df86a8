"""The micro-batcher of the live scorer (a mixin of :class:`~qoq.server.core.LiveScorer`): one thread takes
micro-batches of the queued pairs of every open stream (round-robin across trajectories: server/fairqueue.py),
builds their observation windows and featurizes them outside any lock (in a child process when a
:class:`~qoq.server.featproc.FeaturizerProcess` is given, else in process); a second scores, stores (one write-ahead-log record) and acknowledges them in order while the first
featurizes the next. A failed pair rewinds its trajectory to what is stored; the steps queued after it are dropped
(the client resends from there)."""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from qoq.indexer.errors import InvalidInput
from qoq.indexer.history import StreamWindow
from qoq.indexer.values import LARGE, peak

from .errors import _disk_full
from .exceptions import Aborted, of_pair
from .state import _Item, _Traj

if TYPE_CHECKING:
    from qoq.indexer.engine import Engine

    from .fairqueue import FairQueue
    from .pairs import ScoredPairs
    from .store import PairStore

log = logging.getLogger("qoq.server.core")

SHARED_SECONDS = 1.0  # how long after a micro-batch of several trajectories one trajectory's share stays capped


class MicroBatcher:
    """The batcher's two stages; the state they share with ``submit`` is the scorer's (below)."""

    engine: "Engine"
    store: "PairStore"
    pairs: "ScoredPairs"
    featurizer: object | None
    featurize_lock: threading.Lock
    max_batch: int
    n_batches: int
    n_batched_pairs: int
    batch_sizes: dict[int, int]
    _qlock: threading.Condition
    _queue: "FairQueue[_Item]"
    _stop: bool
    _shared_until: float  # (time.monotonic(); see _share)
    _context_of: "Callable[[_Traj], np.ndarray | None]"
    _handoff: queue.Queue

    def _run(self) -> None:
        """Stage 1 of the batcher: take a micro-batch, featurize it, hand it to the committer -- which
        scores/stores/acknowledges it while this thread featurizes the next one."""
        while True:
            with self._qlock:
                while not self._queue and not self._stop:
                    self._qlock.wait()
                if self._stop and not self._queue:
                    self._handoff.put(None)
                    return
                items = self._queue.take(self.max_batch, self._share())  # (round-robin over trajectories)
                if self._queue.last_keys > 1:
                    self._shared_until = time.monotonic() + SHARED_SECONDS
            try:
                job = (items, *self._stage(items))
            except BaseException as e:  # never let the worker die; fail the batch (in order, by the committer)
                log.exception("micro-batch of %d pairs failed", len(items))
                job = (items, items, None, e)
            self._handoff.put(job)

    def _run_commit(self) -> None:
        """Stage 2: commit micro-batches in the order they were featurized, then resolve duplicates."""
        while True:
            job = self._handoff.get()
            if job is None:
                return
            items, new, vecs, err = job
            try:
                if err is not None:
                    self._fail(new, err)
                elif new:
                    self._commit(new, vecs)
            except BaseException as e:
                if _disk_full(e):  # (not a fault of ours: no traceback; said where the call is refused)
                    log.debug("micro-batch of %d pairs not stored: %s", len(new), e)
                else:
                    log.exception("micro-batch of %d pairs failed", len(new))
                self._fail(new, e)
            dups = [it for it in items if it.duplicate and not it.future.done()]
            try:
                self.pairs.resolve_duplicates(dups)
            except BaseException as e:  # (those alone: rewinding the batch's stored pairs broke their trajectories)
                log.exception("resolving duplicates failed")
                self._fail(dups, e)
            with self._qlock:
                self._qlock.notify_all()

    def _share(self) -> int | None:
        """The most pairs of one trajectory in a micro-batch: a quarter of ``max_batch`` (at least 16) while
        other streams are about -- queued now, or batched beside another within :data:`SHARED_SECONDS` (a
        20 Hz station's next pair arrives while a batch is featurized, and waits for it) -- else no cap."""
        if not self._stop and (self._queue.n_keys > 1 or time.monotonic() < self._shared_until):  # (closing: drain fast)
            return max(16, self.max_batch // 4)
        return None

    def _stage(self, items: list[_Item]) -> tuple[list[_Item], np.ndarray | None, BaseException | None]:
        """Windows + featurize the new pairs of a micro-batch: ``(new items, vectors, error)``."""
        new, wins, acts = [], [], []
        # windows to rebuild from the store (after a restart or a failure) are read before _qlock is taken:
        # submit needs it, and a store read (a log fold first) under it stalled every stream
        ready: dict[int, tuple[int, StreamWindow]] = {}
        broken: dict[int, Exception] = {}  # a trajectory whose window could not be read fails alone (not the batch)
        for t in {id(it.traj): it.traj for it in items if not it.duplicate and it.traj.window is None}.values():
            try:
                ready[id(t)] = self._read_window(t)
            except Exception as e:  # noqa: BLE001 -- its pairs get the error (e.g. a damaged context: DATA_LOSS)
                broken[id(t)] = e
        failed: dict[int, list[_Item]] = {}
        with self._qlock:  # staged counters and windows change under _qlock (see _fail)
            for it in items:
                if it.duplicate:
                    continue
                t = it.traj
                if id(t) in broken:
                    failed.setdefault(id(t), []).append(it)
                    continue
                if it.step != t.staged:
                    _drop(it)
                    continue
                t.staged += 1
                if t.window is None:
                    n, win = ready.pop(id(t), (-1, None))
                    t.window = win if n == t.n == it.step else self._read_window(t)[1]  # (else: changed since)
                wins.append(t.window.push(it.obs))
                acts.append(it.action)
                new.append(it)
        for k, its in failed.items():
            if not _disk_full(broken[k]):  # (a full disk is said where the call is refused, once per 10 s)
                log.error("trajectory %s: its window could not be rebuilt: %s", its[0].traj.id, broken[k])
            self._fail(its, broken[k])
        if not new:
            return new, None, None
        try:
            w, a = np.stack(wins), np.stack(acts)
            # the child featurizer is this thread's alone: a RerankArchive or AddValidation featurizing in
            # process (under featurize_lock) no longer stalls every stream for the length of its chunk
            vecs = self.featurizer.featurize_windows(w, a) if self.featurizer is not None else None
            if vecs is None:  # no child, or it died: the in-process featurizer, shared
                with self.featurize_lock:
                    vecs = self.engine.featurize_windows(w, a)
        except BaseException as e:
            return new, None, e
        self.n_batches += 1
        self.n_batched_pairs += len(new)
        self.batch_sizes[len(new)] = self.batch_sizes.get(len(new), 0) + 1
        return new, vecs, None

    def _read_window(self, t: _Traj) -> tuple[int, StreamWindow]:
        """A trajectory's history window rebuilt from its stored obs: ``(stored pairs it is of, window)``."""
        n = t.n
        # the window of step n holds the h - 1 obs before it (none for h = 1); rows are only appended
        rows = t.rows[max(0, n - t.history + 1):n] if t.history > 1 else []
        win = StreamWindow(t.history, self._context_of(t) if n < t.history - 1 else None)
        if rows:
            for o in self.store.read_rows("obs", rows):
                win.push(o)
        return n, win

    def _commit(self, items: list[_Item], vecs: np.ndarray) -> None:
        bad = ~np.isfinite(vecs).all(axis=1)
        if bad.any():  # those pairs fail alone, after the rest is stored (their later steps are dropped below)
            failed = [it for it, b in zip(items, bad.tolist()) if b]
            try:
                self._store_batch([it for it, b in zip(items, bad.tolist()) if not b], vecs[~bad])
            finally:  # (after: _fail rewinds the trajectory to what is stored, earlier steps of this batch included)
                for it in failed:
                    top = peak(it.obs, it.action)
                    why = ("obs/action values too large for float32?" if top >= LARGE else  # (as engine.featurize says)
                           f"its obs/action values are at most {top:.3g} in size: the policy's loss is NaN/Inf there")
                    self._fail([it], of_pair(InvalidInput(f"trajectory {it.traj.id} step {it.step}: its gradient "
                                                          f"is not finite ({why})"), it.traj.id, it.step))
            return
        self._store_batch(items, vecs)

    def _store_batch(self, items: list[_Item], vecs: np.ndarray) -> None:
        with self.pairs.lock:
            # a pair staged after an earlier step of its trajectory failed (not stored) is dropped
            expect: dict[str, int] = {}
            keep = []
            for j, it in enumerate(items):
                t = it.traj
                nxt = expect.get(t.id, t.n)
                if it.step != nxt:
                    _drop(it)
                    continue
                expect[t.id] = nxt + 1
                keep.append(j)
            if len(keep) != len(items):
                items, vecs = [items[j] for j in keep], vecs[keep]
            if not items:
                return
            results = self.pairs.append(items, vecs)
        with self._qlock:  # stored: resends are checked against the stored digests now
            for it in items:
                if it.traj.pending.get(it.step) is it:
                    del it.traj.pending[it.step]
        for it, r in zip(items, results):
            it.future.set_result(r)

    def _fail(self, items: list[_Item], e: BaseException) -> None:
        with self._qlock:
            for it in items:
                if not it.duplicate:
                    t = it.traj
                    t.window = None  # rebuilt from committed obs
                    t.next_step = t.staged = t.n
                    for step in [s for s in t.pending if s >= t.n]:  # (not queued any more)
                        del t.pending[step]
                if not it.future.done():
                    it.future.set_exception(e if isinstance(e, Exception) else RuntimeError(str(e)))


def _drop(it: _Item) -> None:
    """Fail a pair staged after an earlier step of its trajectory failed (the client resends from there)."""
    it.future.set_exception(of_pair(Aborted(f"trajectory {it.traj.id}: step {it.step} dropped (an earlier step "
                                            "failed)"), it.traj.id, it.step))
