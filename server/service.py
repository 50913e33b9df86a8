"""The gRPC servicer: decode, one call into :class:`~qoq.server.core.LiveScorer`, encode."""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from concurrent.futures import Future
from concurrent.futures import wait as futures_wait
from typing import Callable, Iterator, Sequence

import grpc
import numpy as np
from google.protobuf import unknown_fields
from google.protobuf.message import Message

from qoq.indexer.errors import InvalidInput
from qoq.indexer.scoring import TrajectoryScore
from qoq.indexer.trajectory import Trajectory
from qoq.proto import ACCEPTED
from qoq.proto.qoq.v1 import qoq_pb2 as pb
from qoq.proto.qoq.v1 import qoq_pb2_grpc as pb_grpc

from . import paging
from .auth import TokenAuth
from .core import LiveScorer, PairResult
from .errors import rpc
from .handlers import Undecodable
from .exceptions import TooManyStreams
from .limits import Limits, StationLimiter, label_of
from .storedir import free_bytes

SETS = {pb.VALIDATION_SET_UNSPECIFIED: "positive", pb.POSITIVE: "positive", pb.NEGATIVE: "negative"}


_FLAT: dict = {}  # descriptor -> has no message-typed fields (nothing to recurse into)


def check_unknown(msg: Message) -> None:
    """Reject a request that does not parse, and fields this server does not know (a client built
    from another proto version)."""
    if isinstance(msg, Undecodable):
        raise InvalidInput(msg.reason)
    if len(unknown_fields.UnknownFieldSet(msg)):
        raise InvalidInput(f"{msg.DESCRIPTOR.full_name} has unknown fields (client/server proto versions differ)")
    desc = msg.DESCRIPTOR
    flat = _FLAT.get(desc)
    if flat is None:
        flat = _FLAT[desc] = all(f.message_type is None for f in desc.fields)
    if flat:
        return
    for fd, value in msg.ListFields():
        if fd.message_type is not None and not fd.message_type.GetOptions().map_entry:
            for sub in (value if fd.is_repeated else [value]):
                check_unknown(sub)


def _timeout(context: grpc.ServicerContext) -> float | None:
    t = context.time_remaining()
    return None if t is None or t > 1e6 else max(0.0, t)  # no deadline: grpc reports a huge value


def _nothing() -> None:
    return None


def decode_pair(p: pb.Pair) -> tuple[str, int, np.ndarray, np.ndarray] | tuple[str, int, np.ndarray, np.ndarray, np.ndarray]:
    obs, action, ctx = p.obs, p.action, p.context
    pair = p.trajectory_id, p.step, np.fromiter(obs, np.float32, len(obs)), np.fromiter(action, np.float32, len(action))
    return (*pair, np.fromiter(ctx, np.float32, len(ctx))) if len(ctx) else pair


def encode_score(r: PairResult) -> pb.PairScore:
    return pb.PairScore(trajectory_id=r.trajectory_id, step=r.step, score=r.score, running_mean=r.running_mean,
                        n_pairs=r.n_pairs, duplicate=r.duplicate, pos_max=r.pos_max, neg_max=r.neg_max)


def encode_traj(t: TrajectoryScore, finished: bool = False, idle_s: float | None = None,
                station: str = "") -> pb.TrajectoryScore:
    """``idle_s`` None: absent (a finished trajectory, a reply that does not say it)."""
    return pb.TrajectoryScore(trajectory_id=t.trajectory_id, score=t.score, n_pairs=t.n_pairs, rank=t.rank,
                              in_budget=t.selected, finished=finished, idle_s=idle_s, station=station)


def decode_trajectory(m: pb.TrajectoryData, default_id: str = "") -> Trajectory:
    """``default_id``: the id of a trajectory sent without one (AddValidation's ``validation_id``)."""
    n, d, a = m.n_steps, m.obs_dim, m.action_dim
    if n < 1 or d < 1 or a < 1:
        raise InvalidInput(f"trajectory {m.trajectory_id!r}: n_steps, obs_dim and action_dim must each be at least 1, "
                           f"got {n}, {d}, {a}")
    if len(m.obs) != n * d or len(m.action) != n * a:
        raise InvalidInput(f"trajectory {m.trajectory_id!r}: {len(m.obs)} obs / {len(m.action)} action values "
                           f"do not match n_steps={n}, obs_dim={d}, action_dim={a}")
    c = m.context_steps
    if c < 0 or len(m.context) != c * d:
        raise InvalidInput(f"trajectory {m.trajectory_id!r}: {len(m.context)} context values do not match "
                           f"context_steps={c}, obs_dim={d}")
    return Trajectory(m.trajectory_id or default_id, np.array(m.obs, np.float32).reshape(n, d),
                      np.array(m.action, np.float32).reshape(n, a),
                      context=np.array(m.context, np.float32).reshape(c, d) if c else None)


class ScoringServicer(pb_grpc.ScoringServicer):
    def __init__(self, scorer: LiveScorer, limiter: StationLimiter | None = None, auth: TokenAuth | None = None,
                 max_reply_bytes: int = 16 << 20, max_streams: int = 64) -> None:
        self.scorer = scorer
        self.max_reply_bytes = max_reply_bytes  # the server's grpc.max_send_message_length
        self.max_streams, self._streams, self._streams_lock = max_streams, 0, threading.Lock()
        self._started = time.monotonic()
        self.limiter = limiter or StationLimiter(Limits())
        self.auth = auth

    def token_guard(self, context: grpc.ServicerContext) -> Callable[[], None]:
        """Run per pair of a stream: UNAUTHENTICATED once the stream's token is revoked (see TokenAuth.guard)."""
        return self.auth.guard(context.invocation_metadata()) if self.auth else _nothing

    def open_stream(self) -> None:
        """Take a stream slot (both servers; :meth:`close_stream` gives it back), or TooManyStreams."""
        with self._streams_lock:
            if self._streams >= self.max_streams:
                raise TooManyStreams(f"{self._streams} streams are open, the most this server takes (qoq serve "
                                     "--workers): retry once one ends")
            self._streams += 1

    @property
    def open_streams(self) -> int:
        """ScoreStream calls open now (both servers count them here)."""
        return self._streams

    def close_stream(self) -> None:
        with self._streams_lock:
            self._streams -= 1

    def accept(self, pairs: Sequence[pb.Pair], station: str, label: str | None = None) -> list[Future]:
        """The one way in for pairs (both streams, ScorePairs; sync and aio): charge the station's rate,
        decode, queue. A call the scorer refuses costs the station nothing. ``label``: what a trajectory the call
        opens records (:func:`~qoq.server.limits.label_of`; the station key without one)."""
        label = station if label is None else label
        if not self.limiter.active:
            return self.scorer.submit([decode_pair(p) for p in pairs], label)
        self.limiter.charge(station, len(pairs))
        try:
            return self.scorer.submit([decode_pair(p) for p in pairs], label)
        except BaseException:
            self.limiter.refund(station, len(pairs))
            raise

    @rpc
    def ScoreStream(self, request_iterator: Iterator[pb.Pair], context: grpc.ServicerContext) -> Iterator[pb.PairScore]:
        # A reader thread queues pairs as they arrive (clients may pipeline); results go back in order.
        # ``pending`` holds, in arrival order, the pairs' futures, then the reader's error or its end
        # (None). Each future wakes this thread once, when it is resolved (not when it is queued).
        self.open_stream()
        try:
            yield from self._score_stream(request_iterator, context)
        finally:
            self.close_stream()

    def _score_stream(self, request_iterator: Iterator[pb.Pair], context: grpc.ServicerContext) -> Iterator[pb.PairScore]:
        pending: deque = deque()
        cond = threading.Condition()
        station = self.limiter.station(context)  # (once a stream: its rate is charged to it)
        label = label_of(context, station)  # (what a trajectory it opens records)
        accept, guard = self.accept, self.token_guard(context)
        context.send_initial_metadata((ACCEPTED,))  # the stream is accepted (qoq.client.aio waits for this)

        def wake(_f: Future | None = None) -> None:
            with cond:
                cond.notify()

        def read() -> None:
            last = None
            try:
                for p in request_iterator:
                    guard()
                    check_unknown(p)
                    fut = accept((p,), station, label)[0]
                    with cond:
                        pending.append(fut)
                    fut.add_done_callback(wake)
            except Exception as e:  # noqa: BLE001 -- handed to the response side
                last = e
            finally:
                with cond:
                    pending.append(last)
                    cond.notify()

        threading.Thread(target=read, name="qoq-stream-reader", daemon=True).start()
        while True:
            with cond:
                while not pending or (isinstance(pending[0], Future) and not pending[0].done()):
                    if not cond.wait(0.25):
                        if not context.is_active():
                            return
                        t = _timeout(context)
                        if t is not None and t <= 0:
                            raise TimeoutError("deadline exceeded")
                item = pending.popleft()
            if item is None:
                return
            if isinstance(item, grpc.RpcError):
                return  # the client went away
            if isinstance(item, Exception):
                raise item
            yield encode_score(item.result())

    @rpc
    def ScorePairs(self, request: pb.ScorePairsRequest, context: grpc.ServicerContext) -> pb.ScorePairsResponse:
        check_unknown(request)
        station = self.limiter.station(context)
        futures = self.accept(request.pairs, station, label_of(context, station))
        # one deadline for the call (each result waited the whole of it, so n pairs could take n times it)
        if futures_wait(futures, timeout=_timeout(context)).not_done:
            raise TimeoutError(f"{len(futures)} pairs not scored by the deadline")
        return pb.ScorePairsResponse(scores=[encode_score(f.result()) for f in futures])

    @rpc
    def FinishTrajectory(self, request: pb.FinishTrajectoryRequest, context: grpc.ServicerContext) -> pb.FinishTrajectoryResponse:
        check_unknown(request)
        ts, n, budget = self.scorer.finish(request.trajectory_id, timeout=_timeout(context))
        return pb.FinishTrajectoryResponse(trajectory=encode_traj(ts, True), n_trajectories=n, budget=budget)

    @rpc
    def DiscardTrajectory(self, request: pb.DiscardTrajectoryRequest,
                          context: grpc.ServicerContext) -> pb.DiscardTrajectoryResponse:
        check_unknown(request)
        if not request.if_idle_over_s >= 0 or math.isinf(request.if_idle_over_s):
            raise InvalidInput(f"if_idle_over_s must be a finite number of seconds >= 0, not {request.if_idle_over_s}")
        n_pairs, n, budget = self.scorer.discard(request.trajectory_id, timeout=_timeout(context),
                                                 if_idle_over=request.if_idle_over_s)
        return pb.DiscardTrajectoryResponse(trajectory_id=request.trajectory_id, n_pairs=n_pairs, n_trajectories=n,
                                            budget=budget)

    @rpc
    def GetTrajectory(self, request: pb.GetTrajectoryRequest, context: grpc.ServicerContext) -> pb.GetTrajectoryResponse:
        check_unknown(request)
        if request.page_size < 0:
            raise InvalidInput("page_size must be >= 0")
        ts, pairs, finished, version = self.scorer.trajectory(request.trajectory_id)
        idle = self.scorer.pairs.idle_s([request.trajectory_id])[request.trajectory_id]
        station = self.scorer.pairs.stations([request.trajectory_id])[request.trajectory_id]
        out = pb.GetTrajectoryResponse(trajectory=encode_traj(ts, finished, idle, station))
        if request.include_pairs:
            page, out.next_page_token = paging.pair_page(pairs, request.page_token, request.page_size, version)
            out.pairs.extend(pb.StoredPair(step=s, score=sc, pos_max=p, neg_max=n) for s, sc, p, n in page)
            paging.check_reply(out, len(page), self.max_reply_bytes, f"trajectory {request.trajectory_id!r}'s pairs",
                               "page_size")
        return out

    @rpc
    def ListTrajectories(self, request: pb.ListTrajectoriesRequest, context: grpc.ServicerContext) -> pb.ListTrajectoriesResponse:
        check_unknown(request)
        if request.top_n < 0 or request.page_size < 0:
            raise InvalidInput("top_n and page_size must be >= 0")
        ranking, budget, finished, version = self.scorer.ranking(request.finished_only)
        total = len(ranking)
        if request.top_n:
            ranking = ranking[: request.top_n]
        entries, next_token = paging.page(ranking, request.page_token, request.page_size, version)
        idle = self.scorer.pairs.idle_s(t.trajectory_id for t in entries)
        stations = self.scorer.pairs.stations(t.trajectory_id for t in entries)
        out = pb.ListTrajectoriesResponse(
            trajectories=[encode_traj(t, t.trajectory_id in finished, idle[t.trajectory_id], stations[t.trajectory_id])
                          for t in entries],
            next_page_token=next_token, total=total, budget=budget)
        paging.check_reply(out, len(entries), self.max_reply_bytes, "the ranking", "page_size")
        return out

    @rpc
    def AddValidation(self, request: pb.AddValidationRequest, context: grpc.ServicerContext) -> pb.ValidationResponse:
        check_unknown(request)
        which = SETS.get(request.set)
        if which is None:
            raise InvalidInput(f"unknown validation set {request.set}")
        src = request.WhichOneof("source")
        traj = decode_trajectory(request.trajectory, request.validation_id) if src == "trajectory" else None
        vid, n, rescored = self.scorer.add_validation(which, traj, request.stored_trajectory_id or None,
                                                      request.validation_id or None, timeout=_timeout(context))
        return self._validation_response(vid, n, rescored)

    @rpc
    def RemoveValidation(self, request: pb.RemoveValidationRequest, context: grpc.ServicerContext) -> pb.ValidationResponse:
        check_unknown(request)
        which = SETS.get(request.set)
        if which is None:
            raise InvalidInput(f"unknown validation set {request.set}")
        return self._validation_response(*self.scorer.remove_validation(which, request.validation_id,
                                                                        timeout=_timeout(context)))

    def _validation_response(self, vid: str, n: int, rescored: int) -> pb.ValidationResponse:
        index = self.scorer.engine.index
        return pb.ValidationResponse(validation_id=vid, n_vectors=n, n_pairs_rescored=rescored,
                                     n_positive_trajectories=index.n_trajectories("positive"),
                                     n_negative_trajectories=index.n_trajectories("negative"))

    @rpc
    def RerankArchive(self, request: pb.RerankArchiveRequest, context: grpc.ServicerContext) -> Iterator[pb.RerankUpdate]:
        check_unknown(request)
        if request.budget < 0 or request.top_n < 0 or request.chunk_trajectories < 0:
            raise InvalidInput("budget, top_n and chunk_trajectories must be >= 0")
        def fits(ids: Sequence[str]) -> None:  # (before any scoring: a result too large came after the whole job)
            size, n = paging.ranking_bound(ids, request.top_n)
            paging.fits_or_refuse(size, n, self.max_reply_bytes, f"the ranking of {request.path}", "top_n")

        for kind, value in self.scorer.rerank(request.path, list(request.obs_keys), request.budget or None,
                                              request.chunk_trajectories or 16, fits):
            if not context.is_active():
                return
            if kind == "progress":
                dp, tp, dt, tt = value
                yield pb.RerankUpdate(progress=pb.RerankProgress(done_pairs=dp, total_pairs=tp, done_trajectories=dt,
                                                                 total_trajectories=tt))
            else:
                ranking, budget, n_pairs = value
                top = ranking[: request.top_n] if request.top_n else ranking
                yield pb.RerankUpdate(result=pb.RerankResult(ranking=[encode_traj(t) for t in top], budget=budget,
                                                             n_trajectories=len(ranking), n_pairs=n_pairs))

    @rpc
    def GetInfo(self, request: pb.GetInfoRequest, context: grpc.ServicerContext) -> pb.GetInfoResponse:
        check_unknown(request)
        limits = self.limiter.limits
        return pb.GetInfoResponse(**self.scorer.info(), max_message_bytes=self.max_reply_bytes,
                                  max_pairs_per_call=limits.max_pairs_per_call, rate_limit=limits.rate,
                                  rate_burst=self.limiter.burst if limits.rate else 0.0,
                                  queued_pairs=self.scorer.queued, open_streams=self.open_streams,
                                  uptime_s=time.monotonic() - self._started,
                                  out_of_service=self.scorer.pairs.broken or "",
                                  store_disk_free_bytes=free_bytes(self.scorer.store.dir),
                                  stored_vectors=self.scorer.pairs.vectors_in)

