"""A station that survives server restarts: reconnect with backoff, resend what was not acknowledged.

Pair identity is (trajectory id, step): the server ignores a step it already stored (it answers
``duplicate=True`` with the stored score), so resending every unacknowledged pair after a reconnect
stores each pair exactly once. Every wait has a deadline: ``ack_timeout`` per acknowledgement, the
client's timeouts per call; after ``Backoff.give_up_after`` seconds without progress the last error
is raised."""
from __future__ import annotations

import queue
import random
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Iterator, Sequence, TypeVar

import grpc

from qoq.proto.qoq.v1 import qoq_pb2 as pb

from .messages import context_floats, floats, most_in_flight, nothing_in_flight

if TYPE_CHECKING:
    from .api import QoQClient

T = TypeVar("T")
S = grpc.StatusCode
# worth another try after a pause: server down/restarting, overloaded, timed out, batch dropped
RETRYABLE = frozenset({S.UNAVAILABLE, S.DEADLINE_EXCEEDED, S.RESOURCE_EXHAUSTED, S.ABORTED, S.CANCELLED,
                       S.UNKNOWN})


@dataclass(frozen=True)
class Backoff:
    initial: float = 0.05
    maximum: float = 2.0
    multiplier: float = 2.0
    jitter: float = 0.25          # +- fraction of each delay
    give_up_after: float = 60.0   # seconds without progress

    def delays(self) -> Iterator[float]:
        d = self.initial
        while True:
            yield d * (1 + self.jitter * (2 * random.random() - 1))
            d = min(self.maximum, d * self.multiplier)


class _AckTimeout(grpc.RpcError):
    def code(self) -> grpc.StatusCode:
        return S.DEADLINE_EXCEEDED

    def details(self) -> str:
        return "no acknowledgement within ack_timeout"


def retry_call(fn: Callable[[], T], backoff: Backoff = Backoff(), retryable: frozenset = RETRYABLE) -> T:
    """``fn()``, retried with backoff on retryable status codes (for idempotent calls)."""
    start, delays = time.monotonic(), backoff.delays()
    while True:
        try:
            return fn()
        except grpc.RpcError as e:
            if e.code() not in retryable or time.monotonic() - start > backoff.give_up_after:
                raise
            time.sleep(next(delays))


class _Call:
    """One ScoreStream call: a request queue and a reader thread that queues the responses. ``unsent``: pairs
    held back until acknowledgements make room in the station's window (after a reconnect, more may be pending
    than a lowered window lets through at once)."""

    def __init__(self, client: "QoQClient", timeout: float | None, station: str | None = None) -> None:
        self.requests: queue.Queue = queue.Queue()
        self.unsent: deque[pb.Pair] = deque()
        self.in_flight = 0  # pairs sent on this call and not acknowledged
        self.responses: queue.Queue = queue.Queue()
        self.call = client.stub.ScoreStream(self._gen(), metadata=client.metadata_as(station), wait_for_ready=True,
                                            timeout=timeout or client.stream_timeout)
        threading.Thread(target=self._read, name="qoq-station-reader", daemon=True).start()

    def _gen(self) -> Iterator[pb.Pair]:
        while True:
            item = self.requests.get()
            if item is None:
                return
            yield item

    def _read(self) -> None:
        try:
            for r in self.call:
                self.responses.put(r)
            self.responses.put(None)
        except grpc.RpcError as e:
            self.responses.put(e)
        finally:
            self.requests.put(None)  # the call is over: end grpc's request thread (blocked on the queue)

    def end(self, cancel: bool = False) -> None:
        self.requests.put(None)
        if cancel:
            self.call.cancel()


class ResilientStation:
    """Like :class:`~qoq.client.api.TrajectoryStream` (``send``/``send_async``/``receive``/``finish``/
    ``close``), plus reconnect-and-resend. ``window`` bounds the unacknowledged pairs kept. A pair the
    server refuses (INVALID_ARGUMENT: wrong dims, NaN, a step out of order) raises, and is dropped with the
    pairs sent after it: ``step`` goes back to the step after the last one acknowledged, so the station sends
    a corrected pair for that step next. ``start_step``
    must be the next step the server expects (0 for a new trajectory, else its stored
    ``get_trajectory(id).trajectory.n_pairs``): a later one is refused as out of order on every send.

    While the server is down: ``send`` blocks until the pair is acknowledged, up to
    ``backoff.give_up_after`` seconds without progress (then ``ConnectionError``); ``send_async``
    returns at once until ``window`` pairs wait (64 at 20 Hz: 3.2 s), then waits for the oldest one as
    ``receive`` does; at the first back-pressure refusal the window is lowered to what one trajectory may
    queue on that server (half its ``--max-queue``). A loop that must keep its rate records into its own
    buffer and sends from another thread. Nothing is lost either way: what is unacknowledged is resent after a
    reconnect (at most ``window`` at once, the rest as acknowledgements come).
    Errors: ``grpc.RpcError`` for a refused pair or a non-retryable status, ``ConnectionError`` when
    giving up (or once the client is closed). A ``send`` that raises withdraws its pair (and any sent after
    it), so sending the same obs/action again is safe -- the server answers a duplicate if the pair had
    reached it. Sending the next frame instead first resends the withdrawn pairs at their steps (the server
    may have stored them all the same, their acknowledgement later than ``give_up_after``: resent, each is
    stored once either way) and waits for them, then sends the frame at the step after; if that raises too,
    the frame joins the withdrawn ones -- so no frame is lost and none stored twice, whether the loop retries
    a frame or moves on. Which it does is told by the values (the last withdrawn frame's again: a retry); a
    robot holding still sends equal frames, so a loop that moves on passes ``retry=False`` (and one that
    retries, ``retry=True``) to say which it is. ``flush``, ``close`` and ``finish`` send withdrawn frames
    too. A ``receive``/``flush`` that raises keeps every unacknowledged pair, resent by the next one."""

    def __init__(self, client: "QoQClient", trajectory_id: str, start_step: int = 0, ack_timeout: float = 10.0,
                 backoff: Backoff | None = None, window: int = 64, stream_timeout: float | None = None,
                 on_ack: Callable[[pb.PairScore], None] | None = None, context: object | None = None,
                 station: str | None = None) -> None:
        """``station``: the name its calls give the caller (``open(station=...)``; None: the client's)."""
        client.metadata_as(station)  # (a bad name: ValueError now, not at the first reconnect)
        self.station = station
        self.client, self.trajectory_id, self.step = client, trajectory_id, start_step
        self.context = context  # observations before step 0, sent (and resent) with it
        self.on_ack = on_ack
        self.ack_timeout, self.backoff, self.window = ack_timeout, backoff or Backoff(), window
        self.stream_timeout = stream_timeout
        self._pending: OrderedDict[int, pb.Pair] = OrderedDict()   # sent, not acknowledged (step order)
        self._next_new = start_step  # the step after the last one acknowledged
        self._withdrawn: list[pb.Pair] = []  # frames whose send gave up, at consecutive steps (the server may
                                             # have stored some): sent again before the next new frame
        self._call: _Call | None = None
        self.last: pb.PairScore | None = None
        self.n_acked = self.n_duplicates = self.reconnects = self.resent = 0
        self._fitted = False  # whether the window was fitted to the server's queue (see _fit_window)

    # ---- sending -------------------------------------------------------------------------
    def _ensure_call(self) -> _Call:
        if self._call is None:
            try:
                self._call = _Call(self.client, self.stream_timeout, self.station)
            except ValueError as e:  # grpc: "Cannot invoke RPC: Channel closed!"
                raise ConnectionError(f"trajectory {self.trajectory_id}: the client is closed ({e})") from None
            for p in self._pending.values():  # resend everything not acknowledged, in step order, at most
                self._send_on(self._call, p)  # window at once (after _fit_window, more may be pending)
        return self._call

    def _send_on(self, call: _Call, p: pb.Pair) -> None:
        """Send a pending pair now, or once acknowledgements leave fewer than ``window`` in flight (behind every
        pair held back before it: the server takes a trajectory's steps in order only)."""
        if call.unsent or call.in_flight >= self.window:
            call.unsent.append(p)
        else:
            call.requests.put(p)
            call.in_flight += 1

    def _send_held_back(self, call: _Call) -> None:
        while call.unsent and call.in_flight < self.window:
            p = call.unsent.popleft()
            if self._pending.get(p.step) is p:
                call.requests.put(p)
                call.in_flight += 1

    def send_async(self, obs: Sequence[float], action: Sequence[float], step: int | None = None,
                   retry: bool | None = None) -> int:
        """Send a frame without waiting for its score; ``retry`` tells, after a ``send`` that raised, whether
        this is that frame again (True) or the next one (False); None: the same values are a retry."""
        p = pb.Pair(trajectory_id=self.trajectory_id, obs=floats(obs), action=floats(action))
        if self._withdrawn:
            self._settle(p, step, retry)
        step = self.step if step is None else step
        p.step = step
        if step == 0 and self.context is not None:
            p.context.extend(context_floats(self.context, p.obs))
        while len(self._pending) >= self.window:
            self.receive()
        fresh = self._call is None
        self._pending[step] = p
        self.step = max(self.step, step + 1)
        call = self._ensure_call()  # a new call sends every pending pair, this one included
        if not fresh:
            self._send_on(call, p)
        return step

    def receive(self) -> pb.PairScore:
        """The next acknowledgement (oldest unacknowledged pair), reconnecting as needed."""
        if not self._pending:
            raise RuntimeError(nothing_in_flight(self.trajectory_id))
        start, delays = time.monotonic(), self.backoff.delays()
        while True:
            call = self._ensure_call()
            try:
                r = call.responses.get(timeout=self.ack_timeout)
            except queue.Empty:
                r = _AckTimeout()
            if isinstance(r, pb.PairScore):
                if r.step in self._pending:
                    del self._pending[r.step]
                    self._next_new = max(self._next_new, r.step + 1)
                    self.n_acked += 1
                    self.n_duplicates += r.duplicate
                    self.last = r
                    call.in_flight -= 1
                    self._send_held_back(call)
                    if self.on_ack:
                        self.on_ack(r)
                    return r
                continue  # an answer to a pair acknowledged before a reconnect
            # the call ended (None), failed or timed out: back off, reopen, resend
            if isinstance(r, grpc.RpcError) and r.code() not in RETRYABLE:
                self._drop_call(cancel=True)
                if r.code() == grpc.StatusCode.INVALID_ARGUMENT:  # the oldest pending pair was refused
                    # drop it and those sent after it (resent, they would be out of order); sending goes on
                    # after the last step acknowledged -- kept, every later send failed with this pair's error
                    # for good; and a refused step number (out of order) is not the one to go on from
                    self._pending.clear()
                    self.step = self._next_new
                raise r
            if time.monotonic() - start > self.backoff.give_up_after:
                self._drop_call(cancel=True)
                if isinstance(r, _AckTimeout):  # (the call waits for the server: the timeout hides why)
                    raise ConnectionError(f"trajectory {self.trajectory_id}: no acknowledgement for "
                                          f"{self.backoff.give_up_after:g} s (each wait {self.ack_timeout:g} s: "
                                          f"ack_timeout); {self._why()}") from r
                if isinstance(r, grpc.RpcError):  # (giving up is a ConnectionError, whatever the last answer was)
                    raise ConnectionError(f"trajectory {self.trajectory_id}: gave up after "
                                          f"{self.backoff.give_up_after:g} s without progress: the server answered "
                                          f"{r.code().name}: {r.details()}") from r
                raise ConnectionError(f"trajectory {self.trajectory_id}: ScoreStream ended early")
            self._drop_call(cancel=True)
            if isinstance(r, grpc.RpcError) and r.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                self._fit_window()
            time.sleep(next(delays))
            self.reconnects += 1
            self.resent += len(self._pending)

    def _fit_window(self) -> None:
        """At the first back-pressure refusal: no more pairs in flight than one trajectory may queue (half the
        server's ``--max-queue``), else a window over that was refused, and reconnected, again and again (asked
        then, not at construction: the server may be down then)."""
        if self._fitted:
            return
        try:
            info = self.client.stub.GetInfo(pb.GetInfoRequest(), metadata=self.client.metadata, timeout=5.0)
        except grpc.RpcError:
            return  # (asked again at the next refusal)
        self._fitted = True
        most = most_in_flight(info)
        if most is not None:
            self.window = min(self.window, most)

    def _why(self) -> str:
        """What one call that does not wait for the server says now (a server down, refused TLS, ...)."""
        try:
            self.client.stub.GetInfo(pb.GetInfoRequest(), metadata=self.client.metadata, timeout=5.0)
        except grpc.RpcError as e:
            return f"the server answers {e.code().name}: {e.details()}"
        return ("the server answers other calls (is it overloaded, or is ack_timeout shorter than the time a "
                "score takes on this link?)")

    def _drop_call(self, cancel: bool = False) -> None:
        if self._call is not None:
            self._call.end(cancel)
            self._call = None

    def _settle(self, nxt: pb.Pair, step: int | None, retry: bool | None) -> None:
        """Before the frame after withdrawn ones: the last withdrawn frame again (``retry``; left None, the same
        step or, without one, the same values) is the caller's retry, sent at its step (a duplicate if it had
        been stored); another frame is sent after them. The withdrawn frames before it are resent and
        acknowledged first (else the next frame, sent at a withdrawn step, was refused "already stored with
        another obs/action" where the server had stored the withdrawn one late -- and every frame after it, for
        good). Should that fail, the frame joins the withdrawn ones: a loop that logs the error and moves on
        loses no frame (it lost every one after the first while the server stayed down: a review)."""
        last = self._withdrawn[-1]
        if retry is None:
            retry = (step == last.step if step is not None else
                     (list(nxt.obs), list(nxt.action)) == (list(last.obs), list(last.action)))
        try:
            self._resend(self._withdrawn[:-1] if retry else list(self._withdrawn))
        except (grpc.RpcError, ConnectionError) as e:
            if isinstance(e, grpc.RpcError) and e.code() not in RETRYABLE:  # refused: none of them stored
                self._withdrawn.clear()
            elif not retry:
                nxt.step = last.step + 1
                self._withdrawn.append(nxt)
            raise
        self._withdrawn.clear()
        self.step = last.step if retry else last.step + 1

    def _resend(self, frames: list[pb.Pair]) -> list[pb.PairScore]:
        """Send withdrawn frames again at their steps and wait for their acknowledgements (returned); on an
        error they leave the window again (still withdrawn) and it raises."""
        acks: list[pb.PairScore] = []
        if not frames:
            return acks
        try:
            fresh = self._call is None
            for w in frames:
                self._pending[w.step] = w
            self.step = max(self.step, frames[-1].step + 1)
            call = self._ensure_call()  # (a new call sends every pending pair, these included)
            if not fresh:
                for w in frames:
                    self._send_on(call, w)
            while any(w.step in self._pending for w in frames):
                acks.append(self.receive())
        except (grpc.RpcError, ConnectionError):
            for w in frames:
                self._pending.pop(w.step, None)
            self._step_after_pending()
            raise
        return acks

    def send(self, obs: Sequence[float], action: Sequence[float], step: int | None = None,
             retry: bool | None = None) -> pb.PairScore:
        """Send a frame and wait for its score (``retry``: as :meth:`send_async`)."""
        pair = self._pending[self.send_async(obs, action, step, retry)]
        try:
            while True:
                r = self.receive()
                if r.step == pair.step:
                    return r
        except (grpc.RpcError, ConnectionError) as e:
            self._withdraw(pair.step, e)
            raise

    def _withdraw(self, step: int, e: BaseException | None = None) -> None:
        """A pair whose ``send`` raised is not the station's any more (kept, the caller's natural retry of
        the same frame stored it twice, at a new step): it and those sent after it leave the window. Unless
        the server refused it (then it is not stored), it is remembered for :meth:`_settle`."""
        refused = isinstance(e, grpc.RpcError) and e.code() not in RETRYABLE
        if not refused and step in self._pending:
            self._withdrawn = [self._pending[step]]
        for s in [s for s in self._pending if s >= step]:
            del self._pending[s]
        self._step_after_pending()

    def _step_after_pending(self) -> None:
        """``step`` back to the step after the last one acknowledged or still in flight."""
        self.step = max([self._next_new, *(s + 1 for s in self._pending)])

    def flush(self) -> list[pb.PairScore]:
        """Wait until every pair sent is acknowledged, withdrawn ones sent again first (``close`` and ``finish``
        ended a trajectory without the frames whose sends had raised: the diff review)."""
        out = []
        if self._withdrawn:
            try:
                out += self._resend(list(self._withdrawn))
            except grpc.RpcError as e:
                if e.code() not in RETRYABLE:  # refused: none of them stored
                    self._withdrawn.clear()
                raise
            self._withdrawn.clear()
        while self._pending:
            out.append(self.receive())
        return out

    def close(self) -> list[pb.PairScore]:
        rest = self.flush()
        self._drop_call()
        return rest

    def finish(self) -> pb.FinishTrajectoryResponse:
        self.close()
        try:
            return retry_call(lambda: self.client.finish(self.trajectory_id), self.backoff)
        except grpc.RpcError as e:
            if e.code() not in RETRYABLE:
                raise
            raise ConnectionError(f"trajectory {self.trajectory_id}: gave up finishing after "
                                  f"{self.backoff.give_up_after:g} s: the server answered {e.code().name}: "
                                  f"{e.details()}") from e

    def __enter__(self) -> "ResilientStation":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()  # every pair sent is acknowledged first (resent across reconnects), as finish() does
        else:
            self._drop_call(cancel=True)
