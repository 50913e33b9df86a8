"""Replay recorded demos to a server as teleoperation stations would: station threads each take the next
demo and stream it pair by pair at a sensor rate. ``qoq stream`` and ``qoq demo`` both replay this way."""
from __future__ import annotations

import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

import grpc

from .api import QoQClient, not_reached
from .resilient import Backoff
from qoq.proto.qoq.v1 import qoq_pb2 as pb

# a failure no other demo can get past either: the replay stops taking demos. (UNAVAILABLE among them: a server out
# of service, or one not reached that did not come back while BACK_PRESSURE waited, is gone for every demo)
FATAL = ("UNAUTHENTICATED", "PERMISSION_DENIED", "UNAVAILABLE", "FAILED_PRECONDITION")

# RESOURCE_EXHAUSTED (more stations than the server's --workers, over a --rate-limit, a full queue) and a server
# not reached (a restart: see waited_out): a demo waits and goes on from its first unacknowledged step, until this
# long without progress of any station
BACK_PRESSURE = Backoff(initial=0.2, maximum=2.0, give_up_after=60.0)


def waited_out(e: grpc.RpcError) -> bool:
    """Whether a demo's failure is waited out: back-pressure, or a server not reached (a restart; one that
    answered UNAVAILABLE is out of service, and no wait mends that)."""
    if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
        return True
    return e.code() == grpc.StatusCode.UNAVAILABLE and not_reached(e.details() or "")


Demo = tuple[str, np.ndarray, np.ndarray]  # (trajectory id, obs [T, D], action [T, A])
# (a demo may carry a fourth item: the observations [C, D] before its step 0, sent with it: Pair.context)


def describe(e: Exception) -> tuple[str, bool]:
    """A one-line message for a demo's failure, and whether it dooms every other demo too."""
    code = getattr(e, "code", None)
    if callable(code) and callable(getattr(e, "details", None)):  # a grpc.RpcError
        name = e.code().name
        return f"server answered {name}: {e.details()}", name in FATAL
    return f"{type(e).__name__}: {e}", False


@dataclass
class Replayed:
    latencies: list[float] = field(default_factory=list)  # seconds from send to read, per pair
    finished: int = 0
    duplicates: int = 0  # pairs the server had stored already
    errors: list[str] = field(default_factory=list)  # "trajectory id: message"
    not_streamed: int = 0  # demos left when a fatal error stopped the replay
    wall_s: float = 0.0


def replay(client: QoQClient, demos: Sequence[Demo], stations: int, hz: float, window: int = 1,
           on_score: Callable[[int, str, pb.PairScore], object] | None = None,
           on_finish: Callable[[int, str, pb.FinishTrajectoryResponse], object] | None = None,
           on_tick: Callable[[], object] | None = None, tick_s: float = 0.5) -> Replayed:
    """Stream ``demos`` from ``stations`` threads at ``hz`` pairs per second each (0: as fast as the server
    answers) with up to ``window`` pairs in flight per station. ``on_score(station, id, score)`` sees every
    score, ``on_finish(station, id, response)`` every finished demo, ``on_tick()`` runs every ``tick_s`` while
    the stations stream (a live table). A demo that fails is reported in ``errors`` and the station goes on
    with the next one, unless the failure is one no demo can get past (:data:`FATAL`); back-pressure
    (RESOURCE_EXHAUSTED) and a server restart (:func:`waited_out`) are waited out (:data:`BACK_PRESSURE`)."""
    todo: queue.Queue = queue.Queue()
    for d in demos:
        todo.put(d)
    out, lock, stop = Replayed(), threading.Lock(), threading.Event()
    progress = [time.monotonic()]  # the last acknowledgement of any station (a demo waiting for a slot waits on it)
    period = 1.0 / hz if hz > 0 else 0.0
    window = max(1, window)

    def station(k: int) -> None:
        while not stop.is_set():
            try:
                tid, obs, act, *ctx = todo.get_nowait()
            except queue.Empty:
                return
            lat, dup, stream, acked, resent, delays = [], 0, None, 0, 0, BACK_PRESSURE.delays()
            waited_at = 0  # acked at the last wait
            try:
                while True:  # (again from the first unacknowledged step after back-pressure)
                    try:
                        stream, sent = client.open(tid, start_step=acked, context=ctx[0] if ctx else None,
                                                   station=f"{(getattr(client, 'station_name', None) or 'replay')[:58]}-{k}"), deque()
                        t0 = time.perf_counter() - acked * period
                        for i in range(acked, len(obs)):
                            if period:
                                time.sleep(max(0.0, t0 + i * period - time.perf_counter()))
                            sent.append(time.perf_counter())
                            stream.send_async(obs[i], act[i])
                            while len(sent) >= window or (i == len(obs) - 1 and sent):
                                r = stream.receive()
                                lat.append(time.perf_counter() - sent.popleft())
                                dup += r.duplicate and r.step >= resent  # (not a pair this replay sent before)
                                acked = r.step + 1
                                progress[0] = time.monotonic()
                                if on_score is not None:
                                    on_score(k, tid, r)
                        f = stream.finish()
                        break
                    except grpc.RpcError as e:
                        # back-pressure (stream slots, the rate, the queue) or a restart (waited_out): wait while any
                        # station gets on (a demo kept from a slot by others' demos waited only on itself), or for
                        # the server to come back (a stop mid-replay failed every open demo)
                        stalled = time.monotonic() - progress[0] > BACK_PRESSURE.give_up_after
                        if not waited_out(e) or stop.is_set() or stalled:
                            raise
                        if stream is not None:
                            stream.cancel()
                        resent = max(resent, acked + len(sent))
                        if acked > waited_at:  # progress since the last wait: the backoff starts over (it grew to
                            delays = BACK_PRESSURE.delays()  # 2 s a wait for a --window over half the server's queue)
                        waited_at = acked
                        time.sleep(next(delays))
                if on_finish is not None:
                    on_finish(k, tid, f)
                with lock:  # (after the callback: a demo is finished or an error, never both)
                    out.finished += 1
            except Exception as e:  # noqa: BLE001 -- reported; the next demo unless none can pass
                if stream is not None:
                    stream.cancel()  # (else its request thread and the server's stream slot stay taken)
                msg, fatal = describe(e)
                with lock:
                    out.errors.append(f"{tid}: {msg}")
                if fatal:
                    stop.set()
            finally:
                with lock:
                    out.latencies.extend(lat)
                    out.duplicates += dup

    t0 = time.perf_counter()
    threads = [threading.Thread(target=station, args=(k,), daemon=True) for k in range(stations)]
    for th in threads:
        th.start()
    while any(th.is_alive() for th in threads):
        if on_tick is not None:
            on_tick()
        # timed: Python runs a signal's handler in this thread only once it wakes, so an untimed join missed a
        # Ctrl-C the kernel handed to a station's thread until the replay ended
        next(th for th in threads if th.is_alive()).join(tick_s)
    out.wall_s = time.perf_counter() - t0
    out.not_streamed = todo.qsize() if stop.is_set() else 0
    return out
