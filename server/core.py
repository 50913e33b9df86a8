"""The live scoring core (no gRPC): an Engine, the durable pair store, open-trajectory state and a
micro-batcher (server/batcher.py) that featurizes pairs of all open streams in one call.

Threads: callers ``submit`` pairs (cheap checks, under ``_qlock``); one worker thread drains the
bounded queue (server/fairqueue.py: per trajectory, taken round-robin) in micro-batches, featurizes outside
any lock (in a child process when a :class:`~qoq.server.featproc.FeaturizerProcess` is given, else in
process), then scores + stores
(one write-ahead-log record: see server/store.py) + updates the stored pairs (server/pairs.py) under
their lock, and only then resolves the pairs' futures. Validation updates take that lock too, so a
batch is scored against one index.
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from qoq.indexer.engine import Engine
from qoq.indexer.config import config_differences
from qoq.indexer.errors import ConfigMismatch, EmptyIndex, InvalidInput, NotFound
from qoq.indexer.scoring import TrajectoryScore, default_budget, rank_of, rank_trajectories
from qoq.indexer.trajectory import Trajectory

from . import admin, validation
from .batcher import MicroBatcher
from .contexts import ContextFiles
from .exceptions import Aborted, CallTooLarge, NotIdle, QueueFull, of_pair
from .fairqueue import FairQueue
from .ids import check_id
from .pairs import ScoredPairs
from .resends import check_resends
from .state import PairResult, _Item, _Traj
from .store import PairStore

__all__ = ["Aborted", "LiveScorer", "PairResult", "QueueFull"]

log = logging.getLogger(__name__)


def _what_differs(store_dir: str, engine: Engine) -> str:
    """How the index a store was written with (its snapshot's record) differs from ``engine``'s, in words."""
    from qoq.indexer.index import ValidationIndex

    try:
        was = ValidationIndex.read_meta(Path(store_dir) / "index")["featurizer"]
    except Exception:  # noqa: BLE001 -- no snapshot, or an unreadable one: the hash alone is said
        return ""
    diff = config_differences(was, engine.featurizer.config.to_dict())
    return (f". The store's index was built with other settings ({'; '.join(diff)}): serve it with an index built "
            "so (qoq index build with those settings), or give this index a new --store") if diff else ""


class LiveScorer(MicroBatcher):
    CLOSE_TIMEOUT = 10.0  # seconds close() waits for the micro-batcher to drain
    def __init__(self, engine: Engine, store_dir: str, max_queue: int = 4096, max_batch: int = 256,
                 budget: int | None = None, archive_roots: Sequence[str] = (), featurizer=None,
                 fsync: bool = False, vectors: str = "memory") -> None:
        self.engine = engine
        # optional out-of-process featurizer (server/featproc.py): featurize_windows -> vectors or None
        self.featurizer = featurizer
        self.n_batches = self.n_batched_pairs = 0   # micro-batch statistics (qoq serve prints them)
        self.batch_sizes: dict[int, int] = {}
        self.max_queue, self.max_batch, self.budget = max_queue, max_batch, budget
        self.archive_roots = list(archive_roots)   # RerankArchive may read only under these
        try:
            self.store = PairStore(store_dir, engine.config_hash, engine.featurizer.dim, fsync=fsync)
        except ConfigMismatch as e:  # (a hash alone: what to rebuild was the operator's guess)
            raise ConfigMismatch(f"{e}{_what_differs(store_dir, engine)}") from None
        try:
            self.obs_dim = engine.obs_dim or self.store.state.obs_dim
            self.action_dim = engine.action_dim or self.store.state.action_dim
            self.pairs = ScoredPairs(self.store, engine, vectors)  # (the store's index snapshot replaces engine.index)
            self.contexts = ContextFiles(self.store.dir, fsync)
            for t in self.pairs.trajs.values():  # (a damaged one is said now, not at its trajectory's next pair)
                if t.discarded:
                    self.contexts.drop(t.id)  # (a discard that a kill cut short of its drop)
                elif 0 < t.n < engine.history - 1 and not t.finished:
                    self._context_of(t)
        except BaseException:
            self.store.close()  # stop its background folder (nothing was appended)
            raise
        self._ranked: tuple | None = None       # the last ranking and the state it is of (see ranking)
        self.validation_changes = validation.Changes()  # (a retry refused after its first call made the change)
        self._qlock = threading.Condition()     # queue and acceptance state (next_step, staged, windows)
        self.featurize_lock = threading.Lock()  # one in-process featurizer call at a time
        self._queue: FairQueue[_Item] = FairQueue()  # per trajectory, batched round-robin (server/fairqueue.py)
        self._stop = False
        self._shared_until = 0.0
        self._handoff: queue.Queue = queue.Queue(maxsize=2)  # featurized micro-batches -> committer
        self._worker = threading.Thread(target=self._run, name="qoq-batcher", daemon=True)
        self._committer = threading.Thread(target=self._run_commit, name="qoq-committer", daemon=True)
        self._worker.start()
        self._committer.start()

    # ---- pairs ---------------------------------------------------------------------------
    def _check_pair(self, tid: str, step: int, obs: np.ndarray, action: np.ndarray) -> None:
        if tid not in self.pairs.trajs:  # (one a store held before ids were checked goes on)
            check_id(tid)
        if step < 0:
            raise of_pair(InvalidInput(f"trajectory {tid}: step must be >= 0, got {step}"), tid, step)
        if self.obs_dim is not None and obs.shape != (self.obs_dim,):
            raise of_pair(InvalidInput(f"trajectory {tid} step {step}: obs has {obs.size} values, expected {self.obs_dim}"),
                           tid, step)
        if self.action_dim is not None and action.shape != (self.action_dim,):
            raise of_pair(InvalidInput(f"trajectory {tid} step {step}: action has {action.size} values, "
                                       f"expected {self.action_dim}"), tid, step)
        if not (np.isfinite(obs).all() and np.isfinite(action).all()):
            raise of_pair(InvalidInput(f"trajectory {tid} step {step}: obs/action contain NaN/Inf"), tid, step)

    def _check_context(self, tid: str, step: int, obs: np.ndarray, context: Sequence[float] | None) -> np.ndarray | None:
        """A step 0's context as ``[C, obs_dim]`` rows (the last history - 1 of them), or None."""
        if context is None or not len(context):
            return None
        if step != 0:
            raise of_pair(InvalidInput(f"trajectory {tid} step {step}: only step 0 may carry a context"), tid, step)
        c = np.asarray(context, np.float32).reshape(-1)
        if c.size % obs.size:
            raise of_pair(InvalidInput(f"trajectory {tid} step 0: its context has {c.size} values, not a whole number "
                                       f"of observations of {obs.size}"), tid, 0)
        if not np.isfinite(c).all():
            raise of_pair(InvalidInput(f"trajectory {tid} step 0: its context contains NaN/Inf"), tid, 0)
        return c.reshape(-1, obs.size)[-(self.engine.history - 1):] if self.engine.history > 1 else None

    def _context_of(self, t: _Traj) -> np.ndarray | None:
        if not t.context_read:
            t.context, t.context_read = self.contexts.read(t.id, self.obs_dim), True
        return t.context

    def submit(self, pairs: Sequence[tuple], station: str = "") -> list[Future]:
        """Queue pairs ``(trajectory_id, step, obs, action[, context])``; each future gives a :class:`PairResult`.
        All-or-nothing: a bad pair or a full queue rejects the whole call before anything is queued.
        ``context``: step 0's observations before it (``Pair.context``). ``station``: the caller, recorded by a
        trajectory this call opens."""
        self.pairs.check_in_service()
        if self.engine.index.size("positive") == 0:
            raise EmptyIndex("the positive validation set is empty: AddValidation first")
        checked, contexts = [], {}
        for tid, step, obs, action, *rest in pairs:
            o, a = np.asarray(obs, np.float32).reshape(-1), np.asarray(action, np.float32).reshape(-1)
            self._check_pair(tid, int(step), o, a)
            ctx = self._check_context(tid, int(step), o, rest[0] if rest else None)
            if ctx is not None:
                contexts[len(checked)] = ctx
            checked.append((tid, int(step), o, a))
        if not checked:
            return []
        adds: dict[str, int] = {}
        for tid, _, _, _ in checked:
            adds[tid] = adds.get(tid, 0) + 1
        if FairQueue.never_fits(adds, self.max_queue):  # (would be refused as "queue full" on an idle server, for ever)
            room = self.max_queue - len(checked)
            raise CallTooLarge(f"{len(checked)} pairs in one call ({max(adds.values())} of one trajectory); this server "
                               f"queues at most {self.max_queue} (--max-queue), and a trajectory may hold no more of "
                               f"them than the room left beside it ({max(0, room)} after a call this size, at most "
                               f"{self.max_queue // 2} in a call of one trajectory): split the call")
        with self._qlock:
            why = self._queue.refusal(adds, self.max_queue)
            if why is not None:
                raise QueueFull(f"{why}: slow down")
            # dims again under the lock: with none recorded yet, two first calls of other sizes both passed
            dims = (self.obs_dim if self.obs_dim is not None else checked[0][2].size,
                    self.action_dim if self.action_dim is not None else checked[0][3].size)
            for tid, step, o, a in checked:
                if (o.size, a.size) != dims:
                    raise of_pair(InvalidInput(f"trajectory {tid} step {step}: obs/action have {o.size}/{a.size} "
                                               f"values, expected {dims[0]}/{dims[1]}"), tid, step)
            nexts: dict[str, int] = {}
            for tid, step, _, _ in checked:  # validate order against queue state first (all-or-nothing)
                t = self.pairs.trajs.get(tid)
                if t is not None and t.discarded:
                    raise of_pair(InvalidInput(f"trajectory {tid} was discarded: record it again under a new "
                                               "trajectory id"), tid, step)
                nxt = nexts.get(tid, t.next_step if t else 0)
                if step > nxt:
                    raise of_pair(InvalidInput(f"trajectory {tid}: step {step} out of order (expected {nxt})"), tid, step)
                if step == nxt:
                    if t is not None and (t.finished or t.closing):
                        state = ("being discarded" if t.discarding else "finished" if t.finished
                                 else "being finished")
                        raise of_pair(InvalidInput(f"trajectory {tid} is {state}; it takes no new steps"), tid, step)
                    nexts[tid] = nxt + 1
            check_resends(self.pairs.trajs, checked)  # (a resend with other obs/action refuses the call)
            self.obs_dim, self.action_dim = dims
            firsts = self._store_contexts(checked, contexts)
            futures = []
            for i, (tid, step, o, a) in enumerate(checked):
                t = self.pairs.trajs.get(tid)
                if t is None:
                    t = self.pairs.trajs[tid] = _Traj(tid, self.engine.history, station=station)
                elif t.n == 0 and t.next_step == 0:  # (one whose first pair failed: the station that stores it)
                    t.station = station
                if i in firsts:
                    t.context, t.context_read = contexts.get(i), True
                dup = step < t.next_step
                fut: Future = Future()
                item = _Item(t, step, o, a, fut, dup)  # (a duplicate's are compared with the stored)
                if not dup:
                    t.next_step += 1
                    t.pending[step] = item
                self._queue.append(tid, item)
                futures.append(fut)
            self._qlock.notify_all()
        return futures

    def _store_contexts(self, checked: list[tuple[str, int, np.ndarray, np.ndarray]],
                        contexts: dict[int, np.ndarray]) -> set[int]:
        """Check step 0s against a stored context (a resend with another one refuses the call), then store the
        contexts of new step 0s -- before they are queued (under ``_qlock``). Returns the new step 0s."""
        if self.engine.history == 1:
            return set()
        firsts: set[int] = set()
        known: dict[str, np.ndarray | None] = {}  # the context each trajectory's step 0 is of (stored, or set now)
        for i, (tid, step, _, _) in enumerate(checked):
            if step != 0:
                continue
            if tid not in known:
                t = self.pairs.trajs.get(tid)
                if t is None or t.next_step == 0:  # a new step 0: it sets the context
                    firsts.add(i)
                    known[tid] = contexts.get(i)
                    continue
                known[tid] = self._context_of(t)  # (step 0 queued or stored)
            if i in contexts:  # a resend of step 0 with a context (one without is answered from what is stored)
                was = known[tid]
                if was is None or not np.array_equal(was, contexts[i]):
                    raise of_pair(InvalidInput(f"trajectory {tid} step 0 is already stored "
                                               f"{'without a context' if was is None else 'with another context'}"),
                                  tid, 0)
        for i in firsts:  # (a context write with --fsync is two fsyncs under _qlock, once per new cut demo)
            tid = checked[i][0]
            if i in contexts:
                self.contexts.write(tid, contexts[i])
            else:  # (one a refused or never-stored step 0 left)
                self.contexts.drop(tid)
        return firsts

    # ---- trajectories --------------------------------------------------------------------
    def get(self, tid: str) -> _Traj:
        t = self.pairs.trajs.get(tid)
        if t is None:
            check_id(tid)  # (looked up first: one a store held before ids were checked can be finished, discarded)
        if t is not None and t.discarded:  # (first: a compacted store keeps a discarded take's id, not its pairs)
            raise NotFound(f"trajectory {tid!r} was discarded")
        if t is None or (t.n == 0 and t.next_step == 0):
            raise NotFound(f"unknown trajectory {tid!r}")
        return t

    @contextmanager
    def _closing(self, tid: str, timeout: float | None, discard: bool = False,
                 check: Callable[[_Traj], None] | None = None) -> Iterator[_Traj]:
        """Wait for a trajectory's queued pairs while it takes no new ones, for FinishTrajectory and
        DiscardTrajectory. It is not reported finished until a finish is stored: a finish that timed
        out showed ``finished`` meanwhile (GetTrajectory, finished_only) and then took it back. ``check``
        may refuse it first, in the section that stops its new steps (a step queued before is seen)."""
        with self._qlock:
            t = self.get(tid)
            if check is not None:
                check(t)
            t.closing += 1
            t.discarding += discard
        try:
            with self._qlock:
                if not self._qlock.wait_for(lambda: t.n >= t.next_step, timeout):
                    raise TimeoutError(f"trajectory {tid}: queued pairs not stored in time")
            yield t
        finally:
            with self._qlock:
                t.closing -= 1
                t.discarding -= discard

    def finish(self, tid: str, timeout: float | None = None) -> tuple[TrajectoryScore, int, int]:
        """Close a trajectory (waits for its queued pairs); returns its score, #trajectories, budget."""
        with self._closing(tid, timeout) as t:
            if t.n == 0:
                raise NotFound(f"trajectory {tid!r} has no stored pairs")
            with self.pairs.lock:  # (one section: the score and rank are of the state that was marked finished)
                self.pairs.check_in_service()  # (after close, a second server may own the store: state.json is not ours)
                if t.discarded:  # (by a discard that waited beside this finish)
                    raise NotFound(f"trajectory {tid!r} was discarded")
                self.pairs.mark_finished(t)
                means = self.pairs.means()
        budget = self._budget(len(means))  # (ranked outside the lock: commits do not wait on it)
        return rank_of(means, tid, budget), len(means), budget

    def discard(self, tid: str, timeout: float | None = None, if_idle_over: float = 0.0) -> tuple[int, int, int]:
        """Drop a trajectory (waits for its queued pairs): ``(its stored pairs, #trajectories, budget)``
        after it left. Durable; its rows stay in the store (loaded and rescored with the rest), out of
        every ranking and count. ``if_idle_over`` > 0: only an open take with no pair queued whose last pair
        was stored more than that many seconds ago (else :class:`NotIdle`, nothing changed)."""
        def idle_over(t: _Traj) -> None:
            idle = t.idle_s(time.monotonic())
            if idle is None:
                raise NotIdle(f"trajectory {tid!r} is finished, not idle")
            if t.next_step > t.n:
                raise NotIdle(f"trajectory {tid!r} has pairs queued, not idle")
            if idle <= if_idle_over:
                raise NotIdle(f"trajectory {tid!r} has been idle {idle:.1f} s, not over {if_idle_over:g} s")

        with self._closing(tid, timeout, discard=True, check=idle_over if if_idle_over > 0 else None) as t:
            if t.n == 0:  # (its queued pairs all failed: nothing to leave out, and no stored id to record)
                raise NotFound(f"trajectory {tid!r} has no stored pairs")
            with self.pairs.lock:
                self.pairs.check_in_service()
                if t.discarded:  # (by a discard that waited beside this one)
                    raise NotFound(f"trajectory {tid!r} was discarded")
                self.pairs.mark_discarded(t)
                n_left = self.pairs.counts()["n_trajectories"]
        with self._qlock:  # (never read again: a discarded id takes no pair, and GetTrajectory is NOT_FOUND)
            self.contexts.drop(tid)
        return t.n, n_left, self._budget(n_left)

    def _budget(self, n_trajectories: int) -> int:
        """The budget reported beside a ranking of ``n_trajectories`` (``--budget``, else the default)."""
        return self.budget if self.budget is not None else default_budget(n_trajectories)

    def _rank(self, means: list[tuple[str, float, int]]) -> tuple[list[TrajectoryScore], int]:
        budget = self._budget(len(means))
        return rank_trajectories(means, min(budget, len(means))), budget

    def ranking(self, finished_only: bool = False) -> tuple[list[TrajectoryScore], int, frozenset[str], int]:
        """The ranking of every stored trajectory, the budget, which of them are finished and the version of
        the stored maxes (bumped by every validation change), all of one state; ``finished_only`` leaves out
        those still being recorded, keeping the others' ranks and budget marks (those FinishTrajectory gave)."""
        with self.pairs.lock:
            self.pairs.check_in_service()  # (out of service, memory may hold what the store does not: a validation
            #                                 change whose snapshot failed ranked by scores a restart would not find)
            st = self.store.state  # (what changes a ranking: new pairs, a validation change, a finish, a discard)
            state = (self.pairs.n, self.pairs.version, len(st.finished), len(st.discarded))
            cached = self._ranked
            if cached is None or cached[0] != state:
                means = self.pairs.means()
                finished = self.pairs.finished_ids()
                version = self.pairs.version
        if cached is None or cached[0] != state:  # (ranked outside the lock; one ranking serves every page of it)
            ranking, budget = self._rank(means)
            cached = self._ranked = (state, ranking, budget, finished, version, {})
        _, ranking, budget, finished, version, only = cached
        if finished_only:
            if "finished" not in only:
                only["finished"] = [r for r in ranking if r.trajectory_id in finished]
            ranking = only["finished"]
        return ranking, budget, finished, version

    def trajectory(self, tid: str) -> tuple[TrajectoryScore, list[tuple[int, float, float, float]], bool, int]:
        """A trajectory's score and rank, its stored pairs ``(step, score, positive max, negative max)``,
        whether it is finished and the version of the stored maxes, all of one state."""
        t = self.get(tid)
        with self.pairs.lock:
            self.pairs.check_in_service()  # (as ranking)
            means = self.pairs.means()
            pairs = self.pairs.stored(t)
            finished = t.finished
            version = self.pairs.version
        ts = rank_of(means, tid, self._budget(len(means))) or TrajectoryScore(tid, math.nan, 0)
        return ts, pairs, finished, version

    # ---- validation updates (server/validation.py) ------------------------------------------
    def adopt_dims(self, trajectory: Trajectory) -> None:
        """Check a validation demo's dims against the scored pairs' and record its own where none are (a
        policy that records none: the first validation demo's, as offline), under the lock ``submit``
        records them under."""
        with self._qlock:
            validation.check_dims(self, trajectory)
            if self.obs_dim is None:
                self.obs_dim = self.engine.index.meta["obs_dim"] = int(trajectory.obs.shape[1])
            if self.action_dim is None:
                self.action_dim = self.engine.index.meta["action_dim"] = int(trajectory.action.shape[1])

    def add_validation(self, which: str, trajectory: Trajectory | None = None, stored_id: str | None = None,
                       validation_id: str | None = None, timeout: float | None = None) -> tuple[str, int, int]:
        """See :func:`qoq.server.validation.add_validation`: ``(validation id, vectors added, stored pairs)``."""
        return validation.add_validation(self, which, trajectory, stored_id, validation_id, timeout)

    def remove_validation(self, which: str, validation_id: str, timeout: float | None = None) -> tuple[str, int, int]:
        """See :func:`qoq.server.validation.remove_validation`: ``(validation id, vectors removed, stored pairs)``."""
        return validation.remove_validation(self, which, validation_id, timeout)

    # ---- batch re-ranking, info (server/admin.py) ------------------------------------------
    def rerank(self, path: str, obs_keys: Sequence[str] | None = None, budget: int | None = None,
               chunk: int = 16, check_ids: Callable[[Sequence[str]], None] | None = None) -> Iterator[tuple[str, object]]:
        """See :func:`qoq.server.admin.rerank` (the same ranking as ``Engine.rank``)."""
        return admin.rerank(self, path, obs_keys, budget, chunk, check_ids)

    def info(self) -> dict:
        return admin.info(self)

    @property
    def queued(self) -> int:
        """Pairs in the scoring queue, waiting for a micro-batch (what back-pressure weighs against max_queue)."""
        return len(self._queue)

    def close(self) -> None:
        with self._qlock:
            self._stop = True
            self._qlock.notify_all()
        self._worker.join(timeout=self.CLOSE_TIMEOUT)
        self._committer.join(timeout=self.CLOSE_TIMEOUT)
        with self.pairs.lock:  # a batch still committing (or a validation update) past the joins finishes first,
            self.pairs.broken = "the server is shutting down"  # and none starts after: the store's lock goes next
        if self._worker.is_alive() or self._committer.is_alive():
            log.warning("the micro-batcher did not stop within %g s; its remaining pairs are not stored",
                        self.CLOSE_TIMEOUT)
        if hasattr(self.featurizer, "close"):
            self.featurizer.close()
        self.store.close()
