"""An asyncio client for ``qoq.v1.Scoring`` (grpc.aio): the calls of :mod:`qoq.client.api` as coroutines.

One event loop drives any number of trajectory streams without a thread per stream, so a replay tool
or an asyncio-based station spends much less CPU per pair than with the thread-based client (measured
in benchmarks/serve.py: its ``other_client`` rows). grpcio, protobuf and numpy only (no torch)::

    async with await connect("host:50051", token="...") as client:
        async with client.open("demo_17") as stream:
            for obs, action in recording:
                score = await stream.send(obs, action)   # a PairScore: score, running_mean, n_pairs
        final = await client.finish("demo_17")

Errors are ``grpc.aio.AioRpcError`` (a ``grpc.RpcError``) with the server's status code, as in the
thread-based client. Create and use a client on one event loop. Cancellation is grpc.aio's: a timeout
around a ``send`` (``asyncio.wait_for``) cancels the whole stream, and closing the client cancels its open
streams (a task awaiting one gets ``asyncio.CancelledError``, where the thread-based client raises
CANCELLED).
"""
from __future__ import annotations

import asyncio
import weakref
from pathlib import Path
from typing import Awaitable, Callable, NoReturn, Sequence

import grpc
import grpc.aio
import numpy as np

from qoq.proto import ACCEPTED
from qoq.proto.qoq.v1 import qoq_pb2 as pb

from .api import (KEEPALIVE_S, MAX_MESSAGE_BYTES, PAIRS_PAGE, STREAM_TIMEOUT, ClientBase, StreamClosed, StreamEnded,
                  bearer_token, channel_settings, not_answering, repage, station_name)
from .messages import (add_validation_request, nothing_in_flight, one_per_trajectory, pair_message, score_pairs_request,
                       validation_set)

__all__ = ["AsyncQoQClient", "AsyncTrajectoryStream", "StatusLost", "StreamClosed", "StreamEnded", "connect"]


ACCEPT_WAIT = 0.5  # default seconds a new stream waits for the server's acceptance before its first pair
CORE_INTERNAL = "Internal error from Core"  # grpc.aio's status when a write met the server's status first


class StatusLost(StreamEnded):
    """The stream ended, and grpc.aio replaced the server's status with INTERNAL "Internal error from Core"
    (a pipelined write racing it: grpc issue #36066). The server's own was most often RESOURCE_EXHAUSTED
    (back-pressure: retry) or a refused pair. Open a new stream from ``get_trajectory(id).trajectory.n_pairs``
    and resend from there: a refused pair is refused again, with its real status."""


def _lost(e: grpc.aio.AioRpcError, trajectory_id: str) -> NoReturn:
    """Raise ``e``, or StatusLost (from it) when it is grpc.aio's INTERNAL of a write racing the status."""
    if e.code() == grpc.StatusCode.INTERNAL and e.details() == CORE_INTERNAL:
        raise StatusLost(f"trajectory {trajectory_id}: the stream ended and grpc.aio lost the server's status "
                         f"(INTERNAL {CORE_INTERNAL!r}, grpc issue #36066; often RESOURCE_EXHAUSTED): open a new "
                         "stream from get_trajectory(id).trajectory.n_pairs and resend from there") from e
    raise e


def _cancel_quietly(call: grpc.aio.Call) -> None:
    try:
        call.cancel()
    except Exception:  # noqa: BLE001 -- (its event loop closed: the call went with it)
        pass


async def _paged(fetch: Callable[[str], Awaitable], field: str) -> tuple[object, list]:
    """:func:`qoq.client.api.paged` of awaited replies."""
    attempt = 0
    while True:
        token = ""
        try:
            first = r = await fetch(token)
            out = list(getattr(r, field))
            while r.next_page_token:
                token = r.next_page_token
                r = await fetch(token)
                out.extend(getattr(r, field))
            return first, out
        except grpc.RpcError as e:
            if not repage(e, token, attempt):
                raise
            attempt += 1


class AsyncTrajectoryStream:
    """One trajectory being recorded over one ``ScoreStream`` call: ``await send(obs, action)`` returns
    its running :class:`PairScore`; ``send_async``/``receive`` pipeline several pairs."""

    def __init__(self, client: "AsyncQoQClient", trajectory_id: str, start_step: int = 0,
                 timeout: float | None = None, context: np.ndarray | None = None, station: str | None = None) -> None:
        self.client, self.trajectory_id, self.step = client, trajectory_id, start_step
        self.context = context  # (sent with step 0)
        self._outstanding, self._started, self._closed = 0, False, False
        self._failed = False  # a read raised the call's error (or StreamEnded): the block has seen how it ended
        self._call = client.stub.ScoreStream(metadata=client.metadata_as(station),
                                             timeout=timeout or client.stream_timeout)
        # (dropped without close / cancel, its call held a server stream slot until the 4 h deadline; cancelled
        #  now, what it did not read may not be stored: close a stream, or leave it by ``async with``)
        weakref.finalize(self, _cancel_quietly, self._call)
        self.last: pb.PairScore | None = None

    @property
    def outstanding(self) -> int:
        """Pairs sent whose scores have not been received yet."""
        return self._outstanding

    async def _accepted(self) -> None:
        """Before the first pair: wait for the server to accept the stream (initial metadata with
        ``qoq-accepted``, as the proto promises) or to reject it (auth: a trailers-only status).
        Writing into a stream the server has just closed can replace the server's status with INTERNAL
        (grpc issue #36066); waiting first reports the real one. Errors after acceptance (limits, bad
        pairs) can still meet that race when pairs are pipelined. A server that does not send the marker
        gets the first pair after ``accept_wait`` seconds (``connect(..., accept_wait=0)``: never wait)."""
        self._started = True
        wait = self.client.accept_wait
        if wait <= 0:
            return
        try:
            md = await asyncio.wait_for(asyncio.shield(self._call.initial_metadata()), wait)
        except asyncio.TimeoutError:
            return
        if ACCEPTED in tuple(md or ()):
            return
        try:  # no marker: a rejection (its status follows) or a server that does not send one
            await asyncio.wait_for(self._call.code(), wait)
        except asyncio.TimeoutError:
            return
        self._failed = True
        await self._call.read()  # raises the rejection's status
        raise StreamEnded(f"trajectory {self.trajectory_id}: the server ended the stream before its first pair")

    async def send_async(self, obs: Sequence[float], action: Sequence[float], step: int | None = None) -> int:
        if self._closed:  # (it said the server had ended the stream)
            raise StreamClosed(self.trajectory_id)
        step = self.step if step is None else step
        if not self._started:
            await self._accepted()
        if self._call.done():
            await self._raise_status()
        try:
            await self._call.write(pair_message(self.trajectory_id, step, obs, action, self.context))
        except asyncio.InvalidStateError:  # the call ended (e.g. the server refused an earlier pipelined pair)
            await self._raise_status()
        except grpc.aio.AioRpcError as e:
            self._failed = True  # (the block sees it: not raised again when it ends)
            _lost(e, self.trajectory_id)
        self.step = max(self.step, step + 1)
        self._outstanding += 1
        return step

    async def _raise_status(self) -> None:
        """The ended call's status as the AioRpcError a read would raise (a write only says 'finished')."""
        code = await self._call.code()
        self._failed = True
        if code == grpc.StatusCode.OK:
            raise StreamEnded(f"trajectory {self.trajectory_id}: the server ended the stream")
        _lost(grpc.aio.AioRpcError(code, await self._call.initial_metadata(), await self._call.trailing_metadata(),
                                   await self._call.details()), self.trajectory_id)

    async def receive(self) -> pb.PairScore:
        if self._outstanding <= 0:  # (it waited for a score that would never come)
            raise RuntimeError(nothing_in_flight(self.trajectory_id))
        try:
            r = await self._call.read()
        except grpc.aio.AioRpcError as e:
            self._failed = True
            _lost(e, self.trajectory_id)
        if r is grpc.aio.EOF:
            self._failed = True
            raise StreamEnded(f"trajectory {self.trajectory_id}: the server ended the stream with "
                              f"{self._outstanding} scores outstanding")
        self.last = r
        self._outstanding -= 1
        return r

    async def send(self, obs: Sequence[float], action: Sequence[float], step: int | None = None) -> pb.PairScore:
        await self.send_async(obs, action, step)
        while self._outstanding > 1:
            await self.receive()
        return await self.receive()

    async def close(self) -> list[pb.PairScore]:
        """End the stream; returns the scores still in flight (none on a second call or after :meth:`cancel`,
        as the thread-based stream's; raises the call's error, if any)."""
        if self._closed:  # (after cancel() it raised CancelledError into a task nobody had cancelled)
            return []
        self._closed = True
        await self._call.done_writing()
        rest = []
        while self._outstanding > 0:
            rest.append(await self.receive())
        try:
            while await self._call.read() is not grpc.aio.EOF:  # drain to the status
                pass
        except grpc.aio.AioRpcError as e:
            _lost(e, self.trajectory_id)
        return rest

    async def finish(self) -> pb.FinishTrajectoryResponse:
        """Close the stream, then ask for the final score, rank and budget membership."""
        await self.close()
        return await self.client.finish(self.trajectory_id)

    def cancel(self) -> None:
        self._closed = True
        self._call.cancel()

    async def __aenter__(self) -> "AsyncTrajectoryStream":
        return self

    async def __aexit__(self, *exc) -> None:
        if exc[0] is not None:
            self.cancel()
        elif not self._failed and not self._call.cancelled():  # (a call the server had ended -- it refused a
            await self.close()  # pipelined pair -- was left without a word: the station took the pair as sent;
            #                     close raises it. One cancelled -- a wait_for's timeout, the client closed -- is over)


class AsyncQoQClient(ClientBase):
    """The asyncio twin of :class:`qoq.client.api.QoQClient` (same methods and deadlines, awaited;
    ``channel`` is a ``grpc.aio.Channel``). Unlike the thread-based stream, an ``async with`` stream is
    closed when its block ends; ``send_async`` may raise (a rejected stream); there is no reconnecting
    station (``QoQClient.station``) yet."""

    def __init__(self, channel: grpc.aio.Channel, token: str | None = None, timeout: float | None = 30.0,
                 accept_wait: float = ACCEPT_WAIT, stream_timeout: float | None = STREAM_TIMEOUT,
                 station: str | None = None) -> None:
        super().__init__(channel, token, timeout, stream_timeout, station)
        self.accept_wait = accept_wait

    def open(self, trajectory_id: str, start_step: int = 0, timeout: float | None = None,
             context: np.ndarray | None = None, station: str | None = None) -> AsyncTrajectoryStream:
        """As :meth:`qoq.client.QoQClient.open` (``context``: observations before step 0; ``station``: this
        stream's caller's name for itself)."""
        return AsyncTrajectoryStream(self, trajectory_id, start_step, timeout, context, station)

    async def score_pairs(self, pairs: Sequence[tuple[str, int, Sequence[float], Sequence[float]]],
                          timeout: float | None = None) -> list[pb.PairScore]:
        return list((await self.stub.ScorePairs(score_pairs_request(pairs), **self._kw(timeout))).scores)

    async def finish(self, trajectory_id: str) -> pb.FinishTrajectoryResponse:
        return await self.stub.FinishTrajectory(pb.FinishTrajectoryRequest(trajectory_id=trajectory_id), **self._kw())

    async def discard(self, trajectory_id: str, if_idle_over_s: float = 0.0) -> pb.DiscardTrajectoryResponse:
        req = pb.DiscardTrajectoryRequest(trajectory_id=trajectory_id, if_idle_over_s=if_idle_over_s)
        return await self.stub.DiscardTrajectory(req, **self._kw())

    async def get_trajectory(self, trajectory_id: str, include_pairs: bool = False, page_size: int = 0,
                             page_token: str = "") -> pb.GetTrajectoryResponse:
        req = pb.GetTrajectoryRequest(trajectory_id=trajectory_id, include_pairs=include_pairs, page_size=page_size,
                                      page_token=page_token)
        return await self.stub.GetTrajectory(req, **self._kw())

    async def stored_pairs(self, trajectory_id: str, page_size: int = PAIRS_PAGE) -> list[pb.StoredPair]:
        """All of a trajectory's stored pairs in step order, fetched page by page, all with the maxes of one
        validation state (see :func:`qoq.client.api.paged`)."""
        return (await _paged(lambda token: self.get_trajectory(trajectory_id, True, page_size, token), "pairs"))[1]

    async def list_trajectories(self, top_n: int = 0, page_size: int = 0, page_token: str = "",
                                finished_only: bool = False) -> pb.ListTrajectoriesResponse:
        req = pb.ListTrajectoriesRequest(top_n=top_n, page_size=page_size, page_token=page_token,
                                         finished_only=finished_only)
        return await self.stub.ListTrajectories(req, **self._kw())

    async def ranking(self, top_n: int = 0, page_size: int = 500, finished_only: bool = False) -> list[pb.TrajectoryScore]:
        """The whole (or top-N) ranking, fetched page by page, all of one validation state (see
        :func:`qoq.client.api.paged`), each trajectory once."""
        return one_per_trajectory((await _paged(lambda token: self.list_trajectories(top_n, page_size, token,
                                                                                     finished_only), "trajectories"))[1])

    async def add_validation(self, trajectory_id: str, obs: np.ndarray | None = None, action: np.ndarray | None = None,
                             which: str = "positive", stored: bool = False, validation_id: str = "",
                             context: np.ndarray | None = None) -> pb.ValidationResponse:
        """As :meth:`qoq.client.QoQClient.add_validation`."""
        req = add_validation_request(trajectory_id, obs, action, which, stored, validation_id, context)
        return await self.stub.AddValidation(req, **self._kw())

    async def remove_validation(self, validation_id: str, which: str = "positive") -> pb.ValidationResponse:
        req = pb.RemoveValidationRequest(set=validation_set(which), validation_id=validation_id)
        return await self.stub.RemoveValidation(req, **self._kw())

    async def rerank(self, path: str, budget: int = 0, top_n: int = 0, obs_keys: Sequence[str] = (),
                     on_progress: Callable[[pb.RerankProgress], None] | None = None,
                     timeout: float | None = 3600.0) -> pb.RerankResult:
        req = pb.RerankArchiveRequest(path=str(path), budget=budget, top_n=top_n, obs_keys=list(obs_keys))
        result = None
        async for u in self.stub.RerankArchive(req, metadata=self.metadata, timeout=timeout):
            if u.HasField("result"):
                result = u.result  # (the last update: read on to the status, see QoQClient.rerank)
            elif on_progress:
                on_progress(u.progress)
        if result is None:
            raise RuntimeError("RerankArchive ended without a result")
        return result

    async def info(self) -> pb.GetInfoResponse:
        return await self.stub.GetInfo(pb.GetInfoRequest(), **self._kw())

    async def close(self) -> None:
        await self.channel.close()

    async def __aenter__(self) -> "AsyncQoQClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


async def connect(addr: str, token: str | None = None, root_cert: str | Path | bytes | None = None,
                  client_cert: str | Path | bytes | None = None, client_key: str | Path | bytes | None = None,
                  server_name: str | None = None, timeout: float | None = 30.0,
                  max_message_bytes: int = MAX_MESSAGE_BYTES, wait_ready: float | None = 10.0,
                  accept_wait: float = ACCEPT_WAIT, keepalive: float = KEEPALIVE_S,
                  station: str | None = None) -> AsyncQoQClient:
    """Connect to a QoQ server from a running event loop; the arguments of :func:`qoq.client.connect`,
    plus ``accept_wait`` (see :meth:`AsyncTrajectoryStream._accepted`)."""
    bearer_token(token)  # (before the wait for the server)
    station_name(station)
    options, creds = channel_settings(root_cert, client_cert, client_key, server_name, max_message_bytes, keepalive)
    channel = (grpc.aio.secure_channel(addr, creds, options=options) if creds
               else grpc.aio.insecure_channel(addr, options=options))
    if wait_ready:
        try:
            await asyncio.wait_for(channel.channel_ready(), wait_ready)
        except asyncio.TimeoutError:
            await channel.close()
            raise not_answering(addr, wait_ready, creds is not None, client_cert is not None) from None
    return AsyncQoQClient(channel, token, timeout, accept_wait, station=station)
