"""The serving benchmarks' stations: ``stations`` ScoreStream clients streaming flat out or at a
sensor rate, on the asyncio client (coroutines of one event loop) or the thread-based one (a thread
each), with each pair's latency: from the time it was due (recorded) to its score. At a sensor rate a
station whose last score came late sends its next pair late; latency timed from that late send would
hide the wait (coordinated omission), so it is timed from the schedule, and send-to-score is kept beside
it. Flat out, a pair is due when it is sent."""
from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np


CLIENTS = ("aio", "sync")


def run_streams(addr: str, stations: int, hz: float, seconds: float, obs_dim: int, act_dim: int, tag: str,
                window: int = 1, keep: dict | None = None, client: str = "aio", accept_wait: float | None = None) -> dict:
    """``stations`` stations, each streaming one trajectory at ``hz`` (0: flat out) with up to
    ``window`` pairs in flight (1: each send waits for its score, as a teleop station does);
    latency is due (scheduled) to score, ``p99_ms_from_send`` send to score, ``behind_schedule_max_ms``
    the latest send after its due time. ``keep`` receives each pair's due time and latency (stall_report).
    ``client``: ``aio`` -- every station a coroutine of one event loop (qoq.client.aio) -- or ``sync``,
    every station a thread with the thread-based client (qoq.client). ``accept_wait``: the aio client's
    wait for a stream's acceptance marker (None: its default; 0 for servers that send none)."""
    lat: list[list[float]] = [[] for _ in range(stations)]   # due to score
    sends: list[list[float]] = [[] for _ in range(stations)]  # due times
    late: list[list[float]] = [[] for _ in range(stations)]   # send after due
    period = 1.0 / hz if hz else 0.0
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(512, obs_dim)).astype(np.float32).tolist()
    act = rng.normal(size=(512, act_dim)).astype(np.float32).tolist()
    t0 = time.perf_counter()
    if client == "aio":
        _stations_aio(addr, stations, period, seconds, tag, window, obs, act, lat, sends, late, accept_wait)
    else:
        _stations_threads(addr, stations, period, seconds, tag, window, obs, act, lat, sends, late)
    wall = time.perf_counter() - t0
    ms = np.concatenate([np.asarray(x) for x in lat]) * 1e3
    behind = np.concatenate([np.asarray(x) for x in late]) * 1e3
    r = {"stations": stations, "hz": hz or "max", "window": window, "client": client, "pairs": int(len(ms)),
         "pairs_per_s": len(ms) / wall, "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
         "max_ms": float(ms.max()), "p50_ms_from_send": float(np.percentile(ms - behind, 50)), "p99_ms_from_send": float(np.percentile(ms - behind, 99)),
         "behind_schedule_max_ms": float(behind.max())}
    if keep is not None:
        keep.update(sends=np.concatenate([np.asarray(x) for x in sends]), ms=ms, t0=t0, t1=t0 + wall)
    return r


def _stations_aio(addr: str, stations: int, period: float, seconds: float, tag: str, window: int, obs: list,
                  act: list, lat: list[list[float]], sends: list[list[float]], late: list[list[float]],
                  accept_wait: float | None) -> None:
    import asyncio

    from qoq.client import aio

    async def station(client: "aio.AsyncQoQClient", k: int, stop: float) -> None:
        s = client.open(f"{tag}_s{k}")
        sent: deque[float] = deque()  # due times of the pairs in flight
        t0, i = time.perf_counter() + k * period / max(1, stations), 0
        while True:
            if period:
                await asyncio.sleep(max(0.0, t0 + i * period - time.perf_counter()))
            now = time.perf_counter()
            if now > stop:
                break
            due = t0 + i * period if period else now
            sent.append(due)
            late[k].append(now - due)
            await s.send_async(obs[i % 512], act[i % 512])
            while len(sent) >= window:
                await s.receive()
                sends[k].append(sent[0])
                lat[k].append(time.perf_counter() - sent.popleft())
            i += 1
        while sent:
            await s.receive()
            sends[k].append(sent[0])
            lat[k].append(time.perf_counter() - sent.popleft())
        await s.close()

    async def main() -> None:
        kw = {} if accept_wait is None else {"accept_wait": accept_wait}
        async with await aio.connect(addr, **kw) as client:
            stop = time.perf_counter() + seconds
            await asyncio.gather(*(station(client, k, stop) for k in range(stations)))

    asyncio.run(main())


def _stations_threads(addr: str, stations: int, period: float, seconds: float, tag: str, window: int, obs: list,
                      act: list, lat: list[list[float]], sends: list[list[float]],
                      late: list[list[float]]) -> None:
    from qoq.client import connect

    client = connect(addr)
    stop = time.perf_counter() + seconds

    def station(k: int) -> None:
        s = client.open(f"{tag}_s{k}")
        sent: deque[float] = deque()  # due times of the pairs in flight
        t0, i = time.perf_counter() + k * period / max(1, stations), 0
        while True:
            if period:
                time.sleep(max(0.0, t0 + i * period - time.perf_counter()))
            now = time.perf_counter()
            if now > stop:
                break
            due = t0 + i * period if period else now
            sent.append(due)
            late[k].append(now - due)
            s.send_async(obs[i % 512], act[i % 512])
            while len(sent) >= window:
                s.receive()
                sends[k].append(sent[0])
                lat[k].append(time.perf_counter() - sent.popleft())
            i += 1
        while sent:
            s.receive()
            sends[k].append(sent[0])
            lat[k].append(time.perf_counter() - sent.popleft())
        s.close()

    threads = [threading.Thread(target=station, args=(k,)) for k in range(stations)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    client.close()
