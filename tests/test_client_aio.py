"""The asyncio client (qoq.client.aio) against real servers: the same scores, ranks and errors as the
thread-based client and the in-process Engine; many streams on one event loop; TLS + tokens."""
from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest

from qoq.client import aio
from qoq.indexer.engine import Engine
from server_fixtures import InProcess, artefacts, pki as make_pki, server  # noqa: F401

S = grpc.StatusCode


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 120))


async def _stream(client: aio.AsyncQoQClient, t, prefix: str = "", window: int = 1) -> list:
    """One trajectory, ``window`` pairs in flight; the scores in step order."""
    got = []
    async with client.open(prefix + t.trajectory_id) as s:
        for o, a in zip(t.obs, t.action):
            await s.send_async(o, a)
            while s.outstanding >= window:
                got.append(await s.receive())
        got += await s.close()
    return got


def test_streams_on_one_loop_match_engine_and_sync_client(server, artefacts):
    trajs = artefacts.trajectories
    eng = Engine.load(artefacts.index)
    ranking, scores = eng.rank(trajs, budget=len(trajs) // 2)
    scores = np.split(scores, np.cumsum([len(t) for t in trajs])[:-1])

    async def go():
        async with await aio.connect(server.addr) as c:
            # every trajectory its own stream, all at once on this loop (half of them pipelined)
            got = await asyncio.gather(*(_stream(c, t, window=1 + 3 * (i % 2)) for i, t in enumerate(trajs)))
            fin = await c.finish(trajs[0].trajectory_id)
            return got, fin, await c.ranking(), await c.info(), await c.get_trajectory(trajs[1].trajectory_id, True)

    got, fin, listed, info, one = run(go())
    for t, s, g in zip(trajs, scores, got):
        assert [r.step for r in g] == list(range(len(t)))
        np.testing.assert_allclose([r.score for r in g], s, rtol=0, atol=1e-6)
        np.testing.assert_allclose(g[-1].running_mean, s.mean(), atol=1e-6)
        assert g[-1].n_pairs == len(t)
    assert [r.trajectory_id for r in listed] == [r.trajectory_id for r in ranking]
    np.testing.assert_allclose([r.score for r in listed], [r.score for r in ranking], atol=1e-6)
    want = next(r for r in ranking if r.trajectory_id == trajs[0].trajectory_id)
    assert (fin.trajectory.rank, fin.trajectory.in_budget, fin.n_trajectories) == (want.rank, want.selected, len(trajs))
    assert info.n_stored_pairs == sum(len(t) for t in trajs) and info.config_hash == eng.config_hash
    # the thread-based client reads back exactly what the asyncio one was told (but the idle time, which moves on)
    again = server.client.get_trajectory(trajs[1].trajectory_id, include_pairs=True)
    assert again.trajectory.idle_s >= one.trajectory.idle_s > 0
    one.trajectory.idle_s = again.trajectory.idle_s = 0
    assert one == again
    assert [(r.trajectory_id, r.score) for r in server.client.ranking()] == [(r.trajectory_id, r.score) for r in listed]


def test_unary_calls_and_validation_updates_match_sync_client(server, artefacts):
    t, val = artefacts.trajectories[0], artefacts.validation[2]
    pairs = [(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(5)]

    async def go():
        c = await aio.connect(server.addr)
        try:
            scored = await c.score_pairs(pairs)
            added = await c.add_validation(val.trajectory_id, val.obs, val.action, "positive")
            after_add = await c.get_trajectory(t.trajectory_id, include_pairs=True)
            removed = await c.remove_validation(val.trajectory_id, "positive")
            page = await c.list_trajectories(page_size=1)
            progress = []
            rr = await c.rerank(str(artefacts.archive), on_progress=progress.append)
            return scored, added, after_add, removed, page, rr, progress
        finally:
            await c.close()

    scored, added, after_add, removed, page, rr, progress = run(go())
    ref = Engine.load(artefacts.index).score([t])["max"][:5]
    np.testing.assert_allclose([r.score for r in scored], ref, atol=1e-6)
    assert added.n_vectors == len(val) and added.n_positive_trajectories == 3
    assert removed.n_positive_trajectories == 2
    eng = Engine.load(artefacts.index)
    eng.add_validation([val], "positive")
    np.testing.assert_allclose([p.score for p in after_add.pairs], eng.score([t])["max"][:5], atol=1e-6)
    assert server.client.get_trajectory(t.trajectory_id, include_pairs=True).pairs[0].score == pytest.approx(ref[0], abs=1e-6)
    assert page.total == 1 and len(page.trajectories) == 1
    assert rr == server.client.rerank(str(artefacts.archive))
    assert progress and progress[-1].done_pairs == rr.n_pairs


def test_errors_carry_the_servers_status_codes(server, artefacts):
    async def code(coro) -> grpc.StatusCode:
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await coro
        return e.value.code()

    async def go():
        async with await aio.connect(server.addr) as c:
            s = c.open("bad_dims")
            wrong_dims = await code(s.send([0.0] * 3, [0.0] * 2))
            s2 = c.open("nan")
            nan = await code(s2.send([float("nan")] * 5, [0.0] * 2))
            unknown = await code(c.finish("no_such_trajectory"))
            # the server is still up, and the client goes on after the errors
            ok = await c.open("fine").send([0.0] * 5, [0.0] * 2)
            return wrong_dims, nan, unknown, ok

    wrong_dims, nan, unknown, ok = run(go())
    assert (wrong_dims, nan, unknown) == (S.INVALID_ARGUMENT, S.INVALID_ARGUMENT, S.NOT_FOUND)
    assert ok.n_pairs == 1 and ok.trajectory_id == "fine"


def test_a_pipelined_stream_gets_its_scores_before_an_error_and_a_cancelled_one_leaves_the_server_serving(server):
    async def go():
        async with await aio.connect(server.addr) as c:
            s = c.open("piped")
            for step in (0, 1, 2, 9):  # three pairs in flight, then one out of order
                await s.send_async([0.1 * step] * 5, [0.0] * 2, step=step)
            got = [await s.receive() for _ in range(3)]
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await s.receive()
            gone = c.open("cancelled")
            for step in range(8):
                await gone.send_async([0.2] * 5, [0.1] * 2)
            gone.cancel()  # with its pairs still being scored
            after = await c.open("after").send([0.3] * 5, [0.0] * 2)
            return got, e.value.code(), after, await c.get_trajectory("piped", include_pairs=True)

    got, code, after, piped = run(go())
    assert [r.step for r in got] == [0, 1, 2] and got[-1].n_pairs == 3
    assert code == S.INVALID_ARGUMENT
    assert after.n_pairs == 1 and after.trajectory_id == "after"
    assert [p.step for p in piped.pairs] == [0, 1, 2]  # the out-of-order pair was not stored


def test_no_server_is_a_connection_error():
    with pytest.raises(ConnectionError, match="no QoQ server"):
        run(aio.connect("127.0.0.1:1", wait_ready=0.5))


@pytest.mark.parametrize("aio_server", [False, True], ids=["sync", "aio"])
def test_tls_and_tokens(artefacts, tmp_path, aio_server):
    pki = make_pki(tmp_path)
    tokens = tmp_path / "tokens"
    tokens.write_text("station_a tok-a\n")
    tls = {"root_cert": pki["ca"], "server_name": "localhost"}
    s = InProcess(artefacts.index, tmp_path / "store", insecure=False, tls_cert=str(pki["server"][0]),
                  tls_key=str(pki["server"][1]), tokens=str(tokens), client_token="tok-a", client_kw=tls, aio=aio_server)

    async def go():
        out = {}
        for token in (None, "wrong"):
            async with await aio.connect(s.addr, token, **tls) as c:
                with pytest.raises(grpc.aio.AioRpcError) as e:
                    await c.info()
                codes = set()
                for _ in range(10):  # a rejected stream reports its status, not INTERNAL (see _accepted)
                    with pytest.raises(grpc.aio.AioRpcError) as e2:
                        await c.open("y").send([0.0] * 5, [0.0] * 2)
                    codes.add(e2.value.code())
                out[token] = (e.value.code(), *codes)
        async with await aio.connect(s.addr, "tok-a", **tls) as c:
            out["ok"] = (await c.open("x").send([0.0] * 5, [0.0] * 2)).n_pairs
        with pytest.raises(ConnectionError):  # plaintext against the TLS port
            await aio.connect(s.addr, "tok-a", wait_ready=1.0)
        return out

    try:
        out = run(go())
    finally:
        s.close()
    assert out[None] == out["wrong"] == (S.UNAUTHENTICATED, S.UNAUTHENTICATED)
    assert out["ok"] == 1


def test_a_server_that_sends_no_early_metadata_still_gets_pairs():
    """The proto promises initial metadata on acceptance; a server without it is waited for only
    ``accept_wait`` seconds before the first pair goes out anyway."""
    from concurrent import futures

    from qoq.proto.qoq.v1 import qoq_pb2 as pb
    from qoq.proto.qoq.v1 import qoq_pb2_grpc as pb_grpc

    class Bare(pb_grpc.ScoringServicer):
        def ScoreStream(self, request_iterator, context):
            for n, p in enumerate(request_iterator, 1):
                yield pb.PairScore(trajectory_id=p.trajectory_id, step=p.step, score=0.5, running_mean=0.5, n_pairs=n)

    srv = grpc.server(futures.ThreadPoolExecutor(4))
    pb_grpc.add_ScoringServicer_to_server(Bare(), srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    async def go():
        async with await aio.connect(f"127.0.0.1:{port}", accept_wait=0.2) as c:
            async with c.open("t") as s:
                return [await s.send([0.0], [0.0]) for _ in range(3)]

    try:
        got = run(go())
    finally:
        srv.stop(0)
    assert [(r.step, r.n_pairs) for r in got] == [(0, 1), (1, 2), (2, 3)]


def test_a_send_after_the_stream_failed_raises_the_servers_status(server):
    """A pipelined bad pair ends the call; the next write used to raise asyncio.InvalidStateError
    ('RPC already finished'), losing the server's INVALID_ARGUMENT."""
    async def go():
        async with await aio.connect(server.addr) as c:
            st = c.open("after_error")
            await st.send_async([0.0] * 4, [0.0] * 2)  # wrong obs dim
            await asyncio.sleep(0.5)
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await st.send_async([0.0] * 5, [0.0] * 2)
                await st.receive()
            return e.value

    err = asyncio.run(go())
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "obs has 4 values" in err.details()


def test_a_send_on_a_stream_this_client_closed_says_so_in_both_clients(server):
    """It raised StreamEnded "the server ended the stream ..." (sync: with the pair queued behind the end
    marker, never sent), blaming the server for the client's own close."""
    from qoq.client import StreamClosed

    ok = ([0.0] * 5, [0.0] * 2)
    for end in ("close", "finish", "cancel"):
        st = server.client.open(f"sync_{end}")
        st.send(*ok)
        getattr(st, end)()
        with pytest.raises(StreamClosed, match=f"trajectory sync_{end}: this stream was closed"):
            st.send(*ok)

    async def go(end: str):
        async with await aio.connect(server.addr) as c:
            st = c.open(f"aio_{end}")
            await st.send(*ok)
            r = getattr(st, end)()
            if asyncio.iscoroutine(r):
                await r
            with pytest.raises(StreamClosed, match=f"trajectory aio_{end}: this stream was closed"):
                await st.send(*ok)

    for end in ("close", "finish", "cancel"):
        run(go(end))
    assert server.client.get_trajectory("sync_close").trajectory.n_pairs == 1


def test_back_pressure_on_pipelined_streams_is_never_a_bare_internal_error(artefacts, tmp_path):
    """With the queue full and pairs pipelined, grpc.aio replaced the server's RESOURCE_EXHAUSTED with INTERNAL
    "Internal error from Core" (grpc issue #36066: a write racing the status), which no station retries. The
    client says StatusLost (a StreamEnded: resume from n_pairs), and resuming stores every pair once."""
    s = InProcess(artefacts.index, tmp_path / "store", max_queue=8, aio=True)
    t = artefacts.trajectories[0]
    obs, act = np.resize(t.obs, (100, t.obs.shape[1])), np.resize(t.action, (100, t.action.shape[1]))

    async def stored(c, tid) -> int:
        try:
            return (await c.get_trajectory(tid)).trajectory.n_pairs
        except grpc.aio.AioRpcError as e:  # (refused before its first pair was stored)
            assert e.code() == grpc.StatusCode.NOT_FOUND, (e.code(), e.details())
            return 0

    async def one(c, tid) -> str:
        outcome = "ok"
        for _ in range(200):  # (resume until every pair is in)
            start = await stored(c, tid) if outcome != "ok" else 0
            if start == 100:
                return outcome
            try:
                async with c.open(tid, start_step=start) as st:
                    for k in range(start, 100):
                        await st.send_async(obs[k], act[k])
                        while st.outstanding > 32:
                            await st.receive()
                    while st.outstanding:
                        await st.receive()
                return outcome
            except aio.StatusLost:
                outcome = "lost"
            except grpc.aio.AioRpcError as e:
                assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, (e.code(), e.details())
                outcome = "exhausted"
            await asyncio.sleep(0.05)
        raise AssertionError(f"{tid}: not stored after 200 resumes")

    async def main() -> list:
        async with await aio.connect(s.addr) as c:
            out = await asyncio.gather(*(one(c, f"bp{i}") for i in range(4)))
            for i in range(4):
                g = await c.get_trajectory(f"bp{i}", include_pairs=True)
                assert [p.step for p in g.pairs] == list(range(100))
            return out

    try:
        outcomes = asyncio.run(asyncio.wait_for(main(), 240))
        assert set(outcomes) != {"ok"}, outcomes  # (the queue of 8 did push back)
    finally:
        s.close()


def test_close_and_finish_after_cancel_and_a_receive_with_nothing_in_flight(server):
    """After cancel(), close() and finish() raised CancelledError into a task nobody had cancelled (the thread
    stream returns [] and finishes); receive() with nothing in flight waited for a score that never came, in
    both clients (found by a review of the station client)."""
    z = ([0.0] * 5, [0.0] * 2)

    async def go():
        async with await aio.connect(server.addr) as c:
            s = c.open("aio_cancelled")
            await s.send(*z)
            with pytest.raises(RuntimeError, match="nothing in flight"):
                await s.receive()
            s.cancel()
            assert await s.close() == []
            return await s.finish()

    assert run(go()).trajectory.n_pairs == 1
    st = server.client.open("sync_nothing_in_flight")
    st.send(*z)
    with pytest.raises(RuntimeError, match="nothing in flight"):
        st.receive()
    assert st.finish().trajectory.n_pairs == 1


def test_leaving_a_with_block_raises_a_refusal_the_block_did_not_read_as_the_sync_stream_does(server, artefacts):
    """The server refused the last pipelined pair and ended the call; `async with` saw the call done and
    returned without a word, so the station took the pair as sent (only step 0 stored; a sync/aio congruence
    hunt). Now both clients raise the server's status when the block ends."""
    import time

    t = artefacts.trajectories[0]
    bad = ([0.0] * 3, [0.0] * 2)  # (wrong obs dim)

    async def aio_block(tid):
        async with await aio.connect(server.addr) as c:
            async with c.open(tid) as s:
                await s.send(t.obs[0], t.action[0], 0)
                await s.send_async(*bad, 1)
                await asyncio.sleep(0.5)  # (the refusal arrives: the call is over before the block ends)

    with pytest.raises(grpc.aio.AioRpcError) as e:
        run(aio_block("aio_block"))
    assert e.value.code() == S.INVALID_ARGUMENT and "expected" in e.value.details()
    with pytest.raises(grpc.RpcError) as e2:
        with server.client.open("sync_block") as s:
            s.send(t.obs[0], t.action[0], 0)
            s.send_async(*bad, 1)
            time.sleep(0.5)
    assert e2.value.code() == S.INVALID_ARGUMENT
    assert [server.client.get_trajectory(i).trajectory.n_pairs for i in ("aio_block", "sync_block")] == [1, 1]


def test_leaving_a_with_block_after_its_call_was_cancelled_or_an_error_it_caught_is_quiet(server, artefacts):
    """The exit's close() raised CancelledError into a task nobody had cancelled (a wait_for's timeout on a send,
    the client closed inside the block), and an error the block had caught from a send was raised again (a
    review): as the sync stream, only what the block has not seen is raised when it ends."""
    t = artefacts.trajectories[0]

    async def wait_for_timeout():
        async with await aio.connect(server.addr) as c:
            async with c.open("wf") as s:
                await s.send(t.obs[0], t.action[0], 0)
                try:
                    await asyncio.wait_for(s.send(t.obs[1], t.action[1], 1), 1e-6)
                except asyncio.TimeoutError:
                    pass
        return "quiet"

    async def client_closed():
        c = await aio.connect(server.addr)
        async with c.open("cc") as s:
            await s.send(t.obs[0], t.action[0], 0)
            await c.close()
        return "quiet"

    async def error_caught():
        async with await aio.connect(server.addr) as c:
            async with c.open("ec") as s:
                try:
                    await s.send([0.0] * 3, [0.0] * 2)
                except grpc.aio.AioRpcError as e:
                    assert e.code() == S.INVALID_ARGUMENT
        return "quiet"

    assert [run(f()) for f in (wait_for_timeout, client_closed, error_caught)] == ["quiet"] * 3
