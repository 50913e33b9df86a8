"""The aio server's relay: scorer futures resolved on another thread wake their streams on the
loop, a burst of results in one loop wake-up, and a waiting stream is never left asleep."""
from __future__ import annotations

import asyncio
import threading
from concurrent.futures import Future

from qoq.server.aio import _EOF, _Outbox, _Relay
from server_fixtures import artefacts  # noqa: F401


def _count_wakeups(loop: asyncio.AbstractEventLoop) -> list:
    wakeups = []
    real = loop.call_soon_threadsafe
    loop.call_soon_threadsafe = lambda *a: (wakeups.append(1), real(*a))
    return wakeups


def test_a_burst_of_results_on_another_thread_is_one_loop_wakeup_for_all_streams():
    async def run():
        loop = asyncio.get_running_loop()
        relay = _Relay(loop)
        boxes = [_Outbox(relay) for _ in range(3)]
        done = [Future() for _ in range(6)]
        for i, d in enumerate(done):
            boxes[i % 3].add(d)
        wakeups = _count_wakeups(loop)
        waits = [asyncio.ensure_future(b.wait()) for b in boxes]
        await asyncio.sleep(0)  # every stream is waiting for its oldest result

        def resolve():  # as the committer does: one micro-batch, on another thread
            for i, d in enumerate(done):
                d.set_result(i) if i != 4 else d.set_exception(ValueError("bad pair"))

        th = threading.Thread(target=resolve)
        th.start()
        th.join()
        await asyncio.wait_for(asyncio.gather(*waits), 5)  # all woken (not hang)
        return boxes, len(wakeups)

    boxes, wakeups = asyncio.run(run())
    assert wakeups == 1  # six results, three streams, the loop busy meanwhile: one wake-up
    assert [[f.result() if i != 1 else None for f in b.pending] for i, b in enumerate(boxes)] == \
        [[0, 3], [None, None], [2, 5]]
    assert isinstance(boxes[1].pending[1].exception(), ValueError)  # in its stream's order, for the writer


def test_a_result_resolving_while_the_stream_waits_wakes_it_and_finish_wakes_it():
    async def run():
        relay = _Relay(asyncio.get_running_loop())
        box = _Outbox(relay)
        d = Future()
        box.add(d)
        threading.Timer(0.05, d.set_result, ("late",)).start()
        await asyncio.wait_for(box.wait(), 5)
        first = box.pending.popleft().result()
        waiting = asyncio.ensure_future(box.wait())
        await asyncio.sleep(0)
        box.finish(_EOF)  # the request side ended: the response side is woken to return
        await asyncio.wait_for(waiting, 5)
        return first, box.end

    first, end = asyncio.run(run())
    assert first == "late" and end is _EOF


def test_results_for_a_stream_that_ended_are_dropped_without_waking_the_loop():
    async def run():
        loop = asyncio.get_running_loop()
        errors = []
        loop.set_exception_handler(lambda _loop, ctx: errors.append(ctx))
        relay = _Relay(loop)
        box, open_box = _Outbox(relay), _Outbox(relay)
        late, other = Future(), Future()
        box.add(late)
        open_box.add(other)
        box.close()  # the stream ended early: its pending results are dropped
        wakeups = _count_wakeups(loop)
        threading.Thread(target=late.set_result, args=("late",)).start()
        await asyncio.sleep(0.05)
        closed_wakeups = len(wakeups)
        waiting = asyncio.ensure_future(open_box.wait())
        await asyncio.sleep(0)
        threading.Thread(target=other.set_result, args=("on time",)).start()
        await asyncio.wait_for(waiting, 5)
        return box, closed_wakeups, len(wakeups), errors

    box, closed_wakeups, wakeups, errors = asyncio.run(run())
    assert len(box.pending) == 0 and closed_wakeups == 0  # nothing kept, no loop wake-up for a closed stream
    assert wakeups == 1 and not errors


def test_a_server_stopped_under_busy_streams_leaves_no_pending_task_behind(artefacts, tmp_path):
    """SIGTERM while 40 aio streams pipelined pairs: the loop was stopped under the streams' reader tasks
    the stop had cancelled, and stderr got "Task was destroyed but it is pending!" for each (12-19 lines)."""
    import asyncio
    import signal

    import grpc

    from qoq.client import aio
    from server_fixtures import start_subprocess

    p, addr = start_subprocess(artefacts.index, tmp_path / "store", "--insecure", "--aio")
    acked = []
    try:
        async def main() -> None:
            async with await aio.connect(addr) as c:
                streams = [c.open(f"m{i}") for i in range(40)]

                async def pump(st) -> None:
                    try:
                        for k in range(100000):
                            await st.send_async([0.1 + k * 1e-4] * 5, [0.2] * 2)
                            while st.outstanding > 8:
                                acked.append(await st.receive())
                    except (grpc.RpcError, asyncio.CancelledError, ConnectionError):
                        pass

                tasks = [asyncio.ensure_future(pump(st)) for st in streams]
                await asyncio.sleep(3.0)
                p.send_signal(signal.SIGTERM)
                await asyncio.get_running_loop().run_in_executor(None, p.wait, 60)
                for st in streams:
                    st.cancel()
                await asyncio.gather(*tasks)

        asyncio.run(asyncio.wait_for(main(), 120))
        err = p.stderr.read()
        assert p.returncode == 0 and "Task was destroyed" not in err, err[-2000:]
        assert len(acked) > 40  # (the streams were busy when the stop came)
    finally:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=30)
