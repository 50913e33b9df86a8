"""The aio server's relay: scorer futures resolved on another thread reach the loop's futures,
a burst in one wake-up, and one bad result does not strand the others."""
from __future__ import annotations

import asyncio
import threading
from concurrent.futures import Future

import pytest

from qoq.server.aio import _Relay


def test_relay_resolves_a_burst_in_order_and_isolates_failures():
    async def run():
        loop = asyncio.get_running_loop()
        relay = _Relay(loop)
        done = [Future() for _ in range(5)]
        targets = [loop.create_future() for _ in done]
        for d, t in zip(done, targets):
            relay.watch(d, t)
        wakeups = []
        real = loop.call_soon_threadsafe
        loop.call_soon_threadsafe = lambda *a: (wakeups.append(1), real(*a))  # count loop wake-ups

        def resolve():  # as the committer does: one micro-batch, on another thread
            done[0].set_result("a")
            done[1].cancel()
            done[2].set_exception(ValueError("bad pair"))
            done[3].set_result("d")
            done[4].set_result("e")

        th = threading.Thread(target=resolve)
        th.start()
        th.join()
        results = await asyncio.wait_for(asyncio.gather(*targets, return_exceptions=True), 5)  # (not hang)
        return results, len(wakeups)

    results, wakeups = asyncio.run(run())
    assert results[0] == "a" and results[3] == "d" and results[4] == "e"
    assert isinstance(results[1], asyncio.CancelledError)
    assert isinstance(results[2], ValueError)
    assert wakeups == 1  # the burst was resolved while the loop was busy: one wake-up for all five


def test_relay_skips_targets_the_stream_cancelled():
    async def run():
        loop = asyncio.get_running_loop()
        relay = _Relay(loop)
        d, t = Future(), loop.create_future()
        relay.watch(d, t)
        t.cancel()  # the stream ended early
        d.set_result("late")
        await asyncio.sleep(0.05)
        return t

    t = asyncio.run(run())
    assert t.cancelled()
    with pytest.raises(asyncio.CancelledError):
        t.result()
