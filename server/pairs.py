"""The live scorer's stored pairs: their columns in memory (trajectory code, step, the two maxes, score and
digest of each row, and the projected gradient unless ``vectors='disk'``: then read back from the store for a
validation change), the trajectories they make up, and the store and index snapshot they are durable in.

Everything here is read and changed under ``lock``. The micro-batcher (server/core.py) appends pairs
and answers resends from it; validation updates (server/validation.py) replace the maxes; GetInfo and
the rankings read it. Trajectories are *added* to ``trajs`` by ``LiveScorer.submit`` under its queue
lock alone, so readers iterate over a copy (``list(trajs.values())``)."""
from __future__ import annotations

import logging
import secrets
import threading
import time
from typing import Callable, Iterator

import numpy as np

from qoq.indexer import live
from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput
from qoq.indexer.index import ValidationIndex

from . import recovery
from .activity import ActivityWriter
from .exceptions import Aborted, StoreGone, Unavailable, of_pair
from .state import PairResult, _Grow, _Item, _Traj, pair_digests
from .store import PairStore

log = logging.getLogger(__name__)


VECTORS = ("memory", "disk")  # where the stored pairs' vectors are read from for a validation change


class ScoredPairs:
    def __init__(self, store: PairStore, engine: Engine, vectors: str = "memory") -> None:
        """``vectors``: ``memory`` keeps every stored pair's projected gradient in memory (k x 4 bytes a pair);
        ``disk`` keeps none, and a validation change reads them back from the store's zarr block by block
        (slower, by the store's size; memory stays that of the scores)."""
        if vectors not in VECTORS:
            raise InvalidInput(f"vectors must be one of {VECTORS}, got {vectors!r}")
        self.store, self.engine, self.vectors_in = store, engine, vectors
        self.lock = threading.RLock()
        self.broken: str | None = None  # why the scorer is out of service (see ``append``)
        self._broken_version: int | None = None
        self._broken_lock = threading.Lock()  # (the fold thread and a failing batch may take it out at once)
        self.on_out_of_service: list[Callable[[str], object]] = []  # (the servers' health checks: NOT_SERVING)
        store.on_gone = self._store_gone  # (noticed by the store's fold thread: out of service before any call)
        recovery.open_index(store, engine)
        s = recovery.load(store, engine, keep_vectors=vectors == "memory")
        self._vec, self._codes, self._steps, self._pos, self._neg = s.vec, s.codes, s.steps, s.pos, s.neg
        self.trajs: dict[str, _Traj] = s.trajs
        store.activity = ActivityWriter(store.dir, self.open_idle, store.check_present)
        n = store.state.n_pairs
        self._score = _Grow(np.zeros(n))
        if n:
            self.rescore()
        if not store.index_dir.exists() or engine.index.meta.get("store_version", 0) != store.state.maxes_version:
            self.snapshot()  # (new; or a crash hit a snapshot and the maxes were recomputed: a version past both)

    def check_in_service(self) -> None:
        if self.broken is not None:
            raise Unavailable(self.broken)

    def out_of_service(self, why: str) -> Unavailable:
        """Stop scoring (every later call that scores, changes the store or reads scores -- a ranking, a
        trajectory -- is UNAVAILABLE): memory no longer matches the store, and a restart reads the store
        again. Returns the error to raise."""
        with self._broken_lock:
            first = self.broken is None
            if first:  # (the first reason stays: a later one is its consequence)
                self.broken = why
                self._broken_version = secrets.randbits(62) | (1 << 62)  # (see ``version``)
        log.critical(why)
        if first:
            for tell in list(self.on_out_of_service):
                try:
                    tell(why)
                except Exception:  # noqa: BLE001 -- a hook must not hide the error it is told of
                    log.exception("telling of the server out of service failed")
        return Unavailable(why)

    def _store_gone(self, why: str) -> None:
        if self.broken is None:
            self.out_of_service(why)

    @property
    def n(self) -> int:
        return self._codes.n

    # ---- scores and the index snapshot -----------------------------------------------------
    def rescore(self) -> None:
        """Scores, trajectory sums from the maxes (after a load or a validation change)."""
        n = self.n
        if n == 0:
            return
        if self.engine.index.size("positive") == 0:
            self._score.buf[:n] = np.nan
        else:
            self._score.buf[:n] = live.combine(self.engine.index, self._pos.data, self._neg.data)
        trajs = [self.trajs[tid] for tid in self.store.state.trajectories]  # (by code)
        sums, _ = live.trajectory_sums(self._codes.data, self._score.data, len(trajs))
        for t, s in zip(trajs, sums.tolist()):
            t.total = s

    def snapshot(self) -> None:
        """Persist the index, then the maxes, with a version both carry (see recovery.load)."""
        st = self.store.state
        version = max(st.maxes_version, self.engine.index.meta.get("store_version", 0)) + 1
        self.engine.index.meta["store_version"] = version
        if st.store_id:
            self.engine.index.meta["store_id"] = st.store_id
        self.engine.index.save(self.store.index_dir)
        self.store.rewrite_maxes(self._pos.data, self._neg.data)
        st.maxes_version = version
        st.index_digest = self.store.index_digest()
        self.store.commit()

    @property
    def version(self) -> int:
        """The stored maxes' version: bumped by every validation change, kept across restarts (page tokens
        carry it: see ``qoq.server.paging``). Read under ``lock``. Out of service it is a random number of this
        process: a validation change whose snapshot failed may have left new maxes in memory beside the old
        version, and after a restart the store's next change reaches version + 1 with other maxes."""
        return self.store.state.maxes_version if self._broken_version is None else self._broken_version

    @property
    def vectors(self) -> np.ndarray:
        """The stored projected gradients ``[n, dim]`` (read under ``lock``): a view of memory, or with
        ``vectors='disk'`` all of them read from the store (tests and small stores; rescoring reads blocks)."""
        if self._vec is not None:
            return self._vec.data
        blocks = [b for _, b in self.store.vector_blocks()]
        return np.concatenate(blocks) if blocks else np.zeros((0, self.store.state.dim), np.float32)

    def ready_for_rescoring(self) -> None:
        """Before a validation change (under ``lock``): with the vectors on disk, every stored row is folded into
        zarr now, so that a fold that fails (a full disk) refuses the change before anything of it is made."""
        if self._vec is None:
            self.store.folded_for_reading()

    def maxes_after_add(self, new: np.ndarray, which: str) -> tuple[np.ndarray, np.ndarray]:
        """Both sets' maxes once ``new`` joins set ``which`` (``live.update_after_add`` over the stored vectors)."""
        if self._vec is not None:
            return live.update_after_add(*self.maxes(), self._vec.data, new, which)
        return self._blockwise(lambda block, p, q: live.update_after_add(p, q, block, new, which))

    def maxes_recomputed(self, which: str, index: ValidationIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Set ``which``'s maxes searched again against the index (``live.recompute``; ``index``: another state of
        it, e.g. a copy with a change made), the other set's kept."""
        index = self.engine.index if index is None else index
        if self._vec is not None:
            return live.recompute(self._vec.data, index, which, *self.maxes())
        return self._blockwise(lambda block, p, q: live.recompute(block, index, which, p, q))

    def _blockwise(self, new_maxes: Callable) -> tuple[np.ndarray, np.ndarray]:
        """``new_maxes(vectors, pos, neg)`` over the store's vectors read back block by block (``--vectors disk``)."""
        pos, neg = (np.array(m, np.float64) for m in self.maxes())
        hi = 0
        for lo, block in self.store.vector_blocks():
            hi = lo + len(block)
            pos[lo:hi], neg[lo:hi] = new_maxes(block, pos[lo:hi], neg[lo:hi])
        if hi != self.n:  # (every stored row, or the maxes of those past it would stay as they were)
            raise RuntimeError(f"the store's vectors cover {hi} of the {self.n} stored pairs")
        return pos, neg

    @property
    def scores(self) -> np.ndarray:
        """Each stored pair's score (a view: read under ``lock``)."""
        return self._score.data

    def maxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Each stored pair's max inner product with the positive and the negative set (views)."""
        return self._pos.data, self._neg.data

    def replace_maxes(self, pos: np.ndarray, neg: np.ndarray) -> None:
        """After a validation change: new maxes, the scores and trajectory means from them, a snapshot."""
        self._pos.buf[: len(pos)], self._neg.buf[: len(neg)] = pos, neg
        self.rescore()
        self.snapshot()

    def vectors_of(self, t: _Traj) -> np.ndarray:
        if self._vec is None:
            return self.store.vector_rows(t.rows)
        return self._vec.buf[np.asarray(t.rows, np.int64)].copy()

    # ---- the live path ---------------------------------------------------------------------
    def append(self, items: list[_Item], vecs: np.ndarray) -> list[PairResult]:
        """Score a micro-batch's new pairs (each the next step of its trajectory), store them durably
        (one write-ahead-log record), then update memory. Memory that cannot follow a durable write
        takes the scorer out of service (``broken``): the store holds rows memory does not."""
        with self.lock:
            index = self.engine.index
            pos, neg = live.maxes(index, vecs)
            scores = live.combine(index, pos, neg)
            st = self.store.state
            new_ids: list[str] = []
            new_codes: dict[str, int] = {}  # given to the trajectories only once the batch is durable
            for it in items:
                if it.traj.code is None and it.traj.id not in new_codes:
                    new_codes[it.traj.id] = len(st.trajectories) + len(new_ids)
                    new_ids.append(it.traj.id)
            codes = np.array([it.traj.code if it.traj.code is not None else new_codes[it.traj.id] for it in items],
                             np.int64)
            steps = np.array([it.step for it in items], np.int64)
            obs, act = np.stack([it.obs for it in items]), np.stack([it.action for it in items])
            grows = (((self._vec, vecs),) if self._vec is not None else ()) + (
                (self._codes, codes), (self._steps, steps), (self._pos, pos), (self._neg, neg), (self._score, scores))
            digests = pair_digests(obs, act).tolist()
            self.check_in_service()
            for g, _ in grows:  # every allocation before the append: once it is durable, memory must follow
                g.reserve(len(items))
            try:
                self.store.append({"ids": np.stack([codes, steps], 1), "maxes": np.stack([pos, neg], 1),
                                   "obs": obs, "action": act, "vector": vecs}, new_ids,
                                  [self.trajs[tid].station for tid in new_ids])
            except StoreGone as e:  # (before the record: nothing of this batch was acknowledged)
                raise self.out_of_service(str(e)) from e
            try:
                for it in items:
                    if it.traj.code is None:
                        it.traj.code = new_codes[it.traj.id]
                base = self.n
                for g, arr in grows:
                    g.extend(arr)
                results = []
                now = time.monotonic()
                for j, it in enumerate(items):
                    t = it.traj
                    t.last_pair_at = now
                    t.digests.append(digests[j])  # (before its row: a resend of it finds one or the other)
                    t.rows.append(base + j)
                    t.total += float(scores[j])
                    results.append(PairResult(t.id, it.step, float(scores[j]), t.total / t.n, t.n, False,
                                              float(pos[j]), float(neg[j])))
            except BaseException as e:
                raise self.out_of_service(
                    f"the server stopped scoring after an error past a durable write ({type(e).__name__}: {e}); "
                    f"restart it: every acknowledged pair and these {len(items)} are in the store") from e
        return results

    def resolve_duplicates(self, items: list[_Item]) -> None:
        """Answer repeated steps with what is stored, when they repeat it. A step stored with other
        obs/action (a second station recording under the same id, an id used again) is refused: it used
        to be answered as a duplicate, and that station's demo was dropped without a word. Compared by
        digest (``pair_digests``, kept in memory): no store read under the lock."""
        if not items:
            return
        sent = pair_digests(np.stack([it.obs for it in items]), np.stack([it.action for it in items]))
        with self.lock:
            for it, d in zip(items, sent.tolist()):
                t = it.traj
                if t.discarded:  # (queued before its discard)
                    it.future.set_exception(of_pair(InvalidInput(f"trajectory {t.id} was discarded"), t.id, it.step))
                    continue
                if it.step >= t.n:
                    it.future.set_exception(of_pair(Aborted(f"trajectory {t.id}: step {it.step} was not stored"),
                                                    t.id, it.step))
                    continue
                r = t.rows[it.step]
                if t.digests[it.step] != d:
                    it.future.set_exception(of_pair(InvalidInput(
                        f"trajectory {t.id} step {it.step} is already stored with another obs/action: is another "
                        "station recording under this trajectory id, or was the id used before? This pair was "
                        "not added: record under a new trajectory id"), t.id, it.step))
                    continue
                it.future.set_result(PairResult(t.id, it.step, float(self._score.buf[r]), t.total / t.n, t.n, True,
                                                float(self._pos.buf[r]), float(self._neg.buf[r])))

    # ---- trajectories ----------------------------------------------------------------------
    def mark_finished(self, t: _Traj) -> None:
        self.store.mark_finished(t.id)
        t.finished = True

    def mark_discarded(self, t: _Traj) -> None:
        self.store.mark_discarded(t.id)
        t.discarded, t.window = True, None

    def _live(self) -> Iterator[_Traj]:
        # list(): a copy taken without a thread switch -- submit adds trajectories under its queue lock alone
        return (t for t in list(self.trajs.values()) if t.n and not t.discarded)

    def means(self) -> list[tuple[str, float, int]]:
        """``(id, mean score, stored pairs)`` of every stored trajectory not discarded."""
        with self.lock:
            return [(t.id, t.total / t.n, t.n) for t in self._live()]

    def finished_ids(self) -> frozenset[str]:
        with self.lock:
            return frozenset(t.id for t in self._live() if t.finished)

    def stored(self, t: _Traj) -> list[tuple[int, float, float, float]]:
        """``(step, score, positive max, negative max)`` of each of a trajectory's stored pairs."""
        with self.lock:
            rows = np.asarray(t.rows, np.int64)
            return list(zip(self._steps.buf[rows].tolist(), self._score.buf[rows].tolist(),
                            self._pos.buf[rows].tolist(), self._neg.buf[rows].tolist()))

    def idle_s(self, ids) -> dict[str, float | None]:
        """Each open trajectory's seconds since its last stored pair (0 while pairs of it are queued; None for a
        finished or unknown one). Read without the lock: one float of each (a reply's moment, not a state)."""
        now, trajs = time.monotonic(), self.trajs
        return {tid: None if (t := trajs.get(tid)) is None else t.idle_s(now) for tid in ids}

    def stations(self, ids) -> dict[str, str]:
        """The station that opened each trajectory ('' unknown). Read without the lock (set once, at creation)."""
        trajs = self.trajs
        return {tid: "" if (t := trajs.get(tid)) is None else t.station for tid in ids}

    def open_idle(self) -> dict[str, tuple[float, int]]:
        """Every open trajectory's idle seconds and stored pairs (of those with one): what ``activity.json`` keeps."""
        trajs = dict(self.trajs)  # (one C-level copy: other threads add trajectories meanwhile)
        idle = self.idle_s(tid for tid, t in trajs.items() if t.n)
        return {tid: (v, trajs[tid].n) for tid, v in idle.items() if v is not None}

    def counts(self) -> dict[str, int]:
        with self.lock:
            trajs = list(self.trajs.values())
            return {"n_trajectories": sum(1 for t in trajs if t.n and not t.discarded),
                    "n_open_trajectories": sum(1 for t in trajs if t.n and not t.finished and not t.discarded),
                    "n_discarded_trajectories": sum(1 for t in trajs if t.discarded),
                    "n_discarded_pairs": sum(t.n for t in trajs if t.discarded),
                    "n_stored_pairs": self.n}
