"""Client lifecycle and options: streams close on a normal `with` exit, stations leave nothing
unacknowledged, a TLS name never means plaintext, tokens are checked, and the CLI's streams and
watches survive a closed stdout and a server restart."""
from __future__ import annotations

import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
import zarr

from thread_signal import needs_tgkill
from server_fixtures import OBS_DIM, ACT_DIM, InProcess, PipeLines, artefacts, server  # noqa: F401

OK = ([0.0] * OBS_DIM, [0.0] * ACT_DIM)


def test_a_stream_left_by_a_normal_with_exit_is_closed(server):
    """Only an exception closed it: grpc's request thread and (thread-pool server) an RPC slot stayed taken."""
    with server.client.open("w") as st:
        st.send(*OK)
        st.send_async(*OK)
    assert st._call.done() and st.close() == []  # closed, its last score drained; a second close is a no-op
    assert server.client.get_trajectory("w").trajectory.n_pairs == 2


def test_a_station_with_exit_waits_for_every_acknowledgement(server):
    """A normal exit half-closed the call and forgot the pairs still waiting for an acknowledgement."""
    with server.client.station("s", window=8) as st:
        for _ in range(6):
            st.send_async(*OK)
    assert not st._pending
    assert server.client.get_trajectory("s").trajectory.n_pairs == 6


def test_a_tls_name_asks_for_tls_and_tokens_are_checked():
    from qoq.client.api import ClientBase, channel_settings

    _, creds = channel_settings(None, None, None, "qoq.example", 1 << 20)
    assert creds is not None  # was None: plaintext, with the bearer token in the clear
    assert channel_settings(None, None, None, None, 1 << 20)[1] is None

    ch = grpc.insecure_channel("127.0.0.1:1")
    try:
        assert ClientBase(ch, "tok\n").metadata == (("authorization", "Bearer tok"),)  # (a file's newline)
        with pytest.raises(ValueError, match="whitespace or control"):
            ClientBase(ch, "two words")
    finally:
        ch.close()


def test_the_station_reader_decodes_bytes_ids_as_the_server_side_reader_does(tmp_path):
    from qoq.client.archive import read_demos
    from qoq.indexer.storage import read_archive

    root = zarr.open_group(str(tmp_path / "v2.zarr"), mode="w", zarr_format=2)
    root.create_array("data/obs", data=np.ones((4, 3), np.float32))
    root.create_array("data/action", data=np.ones((4, 2), np.float32))
    root.create_array("meta/episode_ends", data=np.array([2, 4]))
    root.create_array("meta/trajectory_id", data=np.array([b"demo_0", b"demo_1"], dtype="S6"))
    assert [d[0] for d in read_demos(tmp_path / "v2.zarr")] == ["demo_0", "demo_1"]  # was "b'demo_0'"
    assert [t.trajectory_id for t in read_archive(tmp_path / "v2.zarr")] == ["demo_0", "demo_1"]


def test_qoq_stream_into_a_closed_pipe_still_streams_every_demo(server, artefacts):
    """`qoq stream ... | head -1`: each station's next print raised BrokenPipeError, counted as that demo's
    error; every demo after the first pair was left unfinished (and its stream open)."""
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "stream", "--server", server.addr, "--archive",
                          str(artefacts.archive), "--hz", "0", "--stations", "2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.readline()
    p.stdout.close()  # what `head -1` does
    p.wait(timeout=120)
    listed = {t.trajectory_id: t for t in server.client.ranking()}
    assert len(listed) == len(artefacts.trajectories) and all(t.finished for t in listed.values())
    assert all(listed[t.trajectory_id].n_pairs == len(t) for t in artefacts.trajectories)


def test_qoq_top_watch_outlives_a_server_that_goes_away(artefacts, tmp_path):
    s = InProcess(artefacts.index, tmp_path / "store")
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "top", "--server", s.addr, "--watch", "0.2"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = PipeLines(p.stderr)
    try:
        assert "trajectories, budget" in p.stdout.readline()
        s.close()
        assert err.wait_for("retrying in 0.2 s", count=2), err.lines
        assert p.poll() is None  # (it exited 2 at the first failed refresh)
    finally:
        p.kill()
        p.wait(30)
        p.stdout.close()
        err = err.text()
    assert "server answered UNAVAILABLE: retrying in 0.2 s" in err
    assert "is it up, and was it started with --insecure?" in err  # (a server not reached: the hint)


def test_qoq_top_watch_of_a_server_out_of_service_says_why_without_the_reach_hint(artefacts, tmp_path):
    """It appended "is it up, was it started with --insecure?" to the reason of a server that had answered (out
    of service after a storage error: only its restart helps; a review)."""
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        s.scorer.pairs.out_of_service("the server stopped scoring (test): restart it")
        p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "top", "--server", s.addr, "--watch", "0.2"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        err = PipeLines(p.stderr)
        try:
            assert err.wait_for("retrying in 0.2 s", count=2), err.lines  # (a watch outlives it: a restart mends it)
            assert p.poll() is None
        finally:
            p.kill()
            p.wait(30)
            p.stdout.close()
            err = err.text()
    finally:
        s.close()
    assert "server answered UNAVAILABLE: the server stopped scoring (test): restart it" in err
    assert "--insecure" not in err


def test_a_station_goes_on_after_a_refused_pair(server):
    """The refused pair stayed pending and was resent first by every later call: each later send failed
    with its error while the pending list grew."""

    st = server.client.station("p", window=4)
    st.send(*OK)
    with pytest.raises(grpc.RpcError) as e:
        st.send([0.0] * (OBS_DIM + 2), OK[1])
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and st.step == 1 and not st._pending
    assert st.send(*OK).step == 1 and st.send(*OK).n_pairs == 3
    # a refused step number goes on after the last step acknowledged (it went on from the refused one:
    # every later send was out of order for good -- found by a review)
    with pytest.raises(grpc.RpcError) as e:
        st.send(*OK, step=7)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and st.step == 3
    assert st.send(*OK).step == 3
    st.close()
    assert server.client.get_trajectory("p").trajectory.n_pairs == 4


def test_a_station_send_that_raised_can_be_sent_again_without_storing_it_twice(artefacts, tmp_path):
    """The pair stayed pending with the step moved on: station code resending the frame after an error stored
    it twice, at two steps (found by a review: one frame at steps 0-5 after a server outage)."""
    import os


    tokens = tmp_path / "tokens"
    tokens.write_text("a tok-a\n")
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), tokens_check_every=0.0, client_token="tok-a")
    try:
        st = s.client.station("r", ack_timeout=2.0)
        frames = [([float(k)] * OBS_DIM, [0.0] * ACT_DIM) for k in range(4)]
        assert st.send(*frames[0]).n_pairs == 1
        tokens.write_text("b tok-b\n")  # not retryable: the station raises at once
        os.utime(tokens, ns=(time.time_ns(), time.time_ns() + 10**9))
        with pytest.raises(grpc.RpcError) as e:
            st.send(*frames[1])
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and st.step == 1 and not st._pending
        tokens.write_text("a tok-a\n")
        os.utime(tokens, ns=(time.time_ns(), time.time_ns() + 2 * 10**9))
        for f in frames[1:]:  # the frame that raised, sent again, then the rest
            st.send(*f)
        st.close()
        r = s.client.get_trajectory("r", include_pairs=True)
        assert r.trajectory.n_pairs == 4
        assert [p.step for p in r.pairs] == [0, 1, 2, 3]
    finally:
        s.close()


def test_a_station_of_a_closed_client_says_so(server):
    """It raised ValueError('Cannot invoke RPC: Channel closed!') from reconnecting on the closed channel."""
    from qoq.client import connect

    c = connect(server.addr)
    st = c.station("z", ack_timeout=2.0)
    assert st.send(*OK).n_pairs == 1
    c.close()
    with pytest.raises(ConnectionError, match="the client is closed"):
        st.send(*OK)
    assert st.step == 1 and not st._pending


def test_obs_and_actions_that_are_not_real_numbers_are_refused_by_the_client(server):
    """Complex values kept their real part (a warning), strings were parsed as numbers."""
    for bad in (np.array([1j] * OBS_DIM), ["1"] * OBS_DIM):
        with pytest.raises(ValueError, match="must be real numbers"):
            server.client.score_pairs([("c", 0, bad, OK[1])])


def test_a_stream_to_a_server_that_stops_answering_ends_instead_of_hanging(artefacts, tmp_path):
    """No keepalive: a frozen server (or a host gone, a partition) held the stream until its 4 h deadline."""
    import os
    import signal


    from qoq.client import connect
    from server_fixtures import start_subprocess

    p, addr = start_subprocess(artefacts.index, tmp_path / "store", "--insecure")
    try:
        c = connect(addr, keepalive=2.0)
        st = c.open("k")
        assert st.send(*OK).n_pairs == 1
        time.sleep(7)  # an idle open stream: its pings (every 2 s) are not refused as too many
        assert st.send(*OK).n_pairs == 2
        os.kill(p.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(grpc.RpcError) as e:
            st.send(*OK)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE and time.monotonic() - t0 < 20
        c.close()
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)


def test_a_station_that_gives_up_says_why(artefacts, tmp_path):
    """Its call waits for the server, so giving up said only 'no acknowledgement within ack_timeout'."""
    from qoq.client.resilient import Backoff

    s = InProcess(artefacts.index, tmp_path / "store")
    st = s.client.station("g", ack_timeout=0.3, backoff=Backoff(give_up_after=1.0))
    assert st.send(*OK).n_pairs == 1
    s.running.stop(grace=0)  # the server is gone (its client stays)
    with pytest.raises(ConnectionError, match=r"no acknowledgement for 1 s \(each wait .* s: ack_timeout\); the server answers UNAVAILABLE"):
        st.send(*OK)
    assert st.step == 1 and not st._pending  # withdrawn: sending it again is safe
    s.client.close()


@pytest.mark.parametrize("mode", ["next_frame", "same_frame", "pipelined"])
def test_a_station_goes_on_after_a_pair_acknowledged_too_late_was_stored(artefacts, tmp_path, monkeypatch, mode):
    """A send that gave up (its acknowledgement later than give_up_after) withdrew its step; the server had
    stored the pair all the same, so the next frame at that step was refused "already stored with another
    obs/action" -- and so was every frame after it, for good (the station went back to that step each time).
    Pipelined, frames sent meanwhile must not be stored twice or out of order either."""
    import qoq.server.service as service
    from qoq.client.resilient import Backoff

    real, gave_up = service.encode_score, threading.Event()

    def slow(r):  # the pair is stored; its answers (to the resends too) come after the station gave up
        if r.trajectory_id == "late" and r.step == 1:
            gave_up.wait(30)  # (ordered, not timed: a late station thread once got its answer first)
        return real(r)

    monkeypatch.setattr(service, "encode_score", slow)
    s = InProcess(artefacts.index, tmp_path / "store", aio=False)
    try:
        st = s.client.station("late", ack_timeout=30.0, backoff=Backoff(give_up_after=60.0))
        frames = [([0.1 * k] * OBS_DIM, [0.0] * ACT_DIM) for k in range(5)]
        assert st.send(*frames[0]).step == 0  # (the first pair, featurizer warm-up included, with time to spare)
        st.ack_timeout, st.backoff = 0.3, Backoff(give_up_after=1.0)
        try:
            with pytest.raises(ConnectionError):
                st.send(*frames[1])
        finally:  # (a failure here must not leave the server's threads waiting 30 s each in slow)
            gave_up.set()
        st.ack_timeout, st.backoff = 30.0, Backoff(give_up_after=60.0)
        if mode == "same_frame":  # the same frame again: a duplicate of the stored pair
            r = st.send(*frames[1])
            assert (r.step, r.duplicate) == (1, True)
        if mode == "pipelined":
            for f in frames[2:]:
                st.send_async(*f)
            got = st.flush()
        else:
            got = [st.send(*f) for f in frames[2:]]
        assert [(r.step, r.duplicate) for r in got] == [(2, False), (3, False), (4, False)]
        stored = s.client.stored_pairs("late")
        assert [p.step for p in stored] == [0, 1, 2, 3, 4]
        obs = s.scorer.store.read_rows("obs", range(s.scorer.store.state.n_pairs))[:, 0]
        np.testing.assert_allclose(obs, [0.1 * k for k in range(5)], atol=1e-6)  # each frame once, in order
    finally:
        s.close()


@pytest.mark.parametrize("cfg", [{"max_workers": 1}, {"rate_limit": 200.0, "rate_burst": 8.0}],
                         ids=["stream_slots", "rate_limit"])
def test_a_replay_waits_out_back_pressure_instead_of_dropping_demos(artefacts, tmp_path, cfg):
    """qoq stream with more stations than the server's --workers, or over its --rate-limit: every demo but
    the first met RESOURCE_EXHAUSTED, was reported and skipped (one left half-stored); the README calls it
    back-pressure, to retry later (found by a review of the station client)."""
    from qoq.client.replay import replay

    srv = InProcess(artefacts.index, tmp_path / "store", **cfg)
    try:
        demos = [(f"bp_{t.trajectory_id}", t.obs, t.action) for t in artefacts.trajectories[:4]]
        out = replay(srv.client, demos, stations=3, hz=0, window=2)
        assert out.errors == [] and out.finished == 4 and out.duplicates == 0, out.errors
        stored = {r.trajectory_id: r.n_pairs for r in srv.client.ranking()}
        assert stored == {tid: len(o) for tid, o, _ in demos}
    finally:
        srv.close()


def test_a_replay_waits_for_a_stream_slot_longer_than_its_give_up_time_while_others_stream(artefacts, tmp_path,
                                                                                           monkeypatch):
    """The give-up time counted per demo: a station kept from the one slot by the others' demos gave up (one
    demo dropped at the real 60 s when demos take longer; found by the review of the diff). Scaled down."""
    from qoq.client import replay as rp
    from qoq.client.resilient import Backoff

    monkeypatch.setattr(rp, "BACK_PRESSURE", Backoff(initial=0.05, maximum=0.1, give_up_after=0.8))
    srv = InProcess(artefacts.index, tmp_path / "store", max_workers=1)
    try:
        t = artefacts.trajectories[0]
        demos = [(f"slot_{k}", t.obs[:12], t.action[:12]) for k in range(3)]  # 12 at 10 Hz: 1.2 s each (the
        # third waits 2.4 s; a slot's hand-over between demos, ~0.1 s under load, stays well within 0.8 s)
        assert len(demos[0][1]) == 12
        out = rp.replay(srv.client, demos, stations=3, hz=10)
        assert out.errors == [] and out.finished == 3, out.errors
    finally:
        srv.close()


@needs_tgkill
def test_qoq_stream_stops_on_a_ctrl_c_handed_to_a_station_thread(server, artefacts, tmp_path):
    """The replay's main thread joined its stations untimed, and Python runs a signal's handler in the main
    thread once it wakes: a SIGINT the kernel handed to a station's thread went unseen until every demo was
    streamed. Sent with tgkill to a thread other than the main one."""
    import signal

    from thread_signal import other_threads, qoq_taking_sigint, signal_other_thread

    from qoq.indexer.storage import write_zarr

    arch = write_zarr(tmp_path / "a.zarr", artefacts.trajectories[:4])
    p = subprocess.Popen(qoq_taking_sigint("stream", "--server", server.addr, "--archive", str(arch), "--hz", "1",
                                           "--stations", "2", "--quiet"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while (server.client.info().n_stored_pairs < 2 or not other_threads(p.pid, signal.SIGINT)) \
                and time.monotonic() < deadline and p.poll() is None:  # streaming (1 Hz: 32 s), stations up
            time.sleep(0.2)
        assert p.poll() is None, p.stderr.read()[-2000:]
        signal_other_thread(p.pid, signal.SIGINT)
        t0 = time.monotonic()
        assert p.wait(timeout=60) == 130 and "interrupted" in p.stderr.read()
        assert time.monotonic() - t0 < 6  # (at once; it was seen when the replay ended, ~30 s later)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@pytest.mark.parametrize("loop", ["moves on", "moves on, equal frames", "retries"])
def test_a_station_down_for_several_sends_loses_no_frame_and_stores_none_twice(artefacts, tmp_path, loop):
    """Only the first withdrawn frame was remembered: with the server down for three sends, a loop that logs
    the error and moves on lost frames 1 and 2 without a word (frame 3 stored at step 1: a review). Withdrawn
    frames now queue up and go before the next new one; a loop that retries each frame stores each once; equal
    frames (a robot holding still) sent with retry=False are not taken for retries."""
    from server_fixtures import ReservedPort

    from qoq.client import Backoff, connect

    held = ReservedPort()  # a port nothing listens on yet (held until the server binds it)
    port = held.port
    c = connect(f"127.0.0.1:{port}", wait_ready=None)
    still = loop == "moves on, equal frames"
    frames = [([0.5 if still else float(k)] * OBS_DIM, [0.0] * ACT_DIM) for k in range(5)]
    st = c.station("w", ack_timeout=0.3, backoff=Backoff(initial=0.05, give_up_after=0.6))
    srv = None
    try:
        for k in range(3):  # the server is down: each send gives up
            tries = 2 if loop == "retries" else 1
            for _ in range(tries):
                with pytest.raises(ConnectionError):
                    st.send(*frames[k], retry=False if still else None)
            if loop == "retries":
                break  # (a retrying loop stays on its frame until the server is back)
        held.release()
        srv = InProcess(artefacts.index, tmp_path / "store", port=port)
        grpc.channel_ready_future(c.channel).result(30)  # (its reconnect backoff, up to 2 s, outlasts give_up_after)
        sent = [0] if loop == "retries" else [0, 1, 2]
        if loop == "retries":
            st.send(*frames[0])
            for k in (1, 2):
                st.send(*frames[k])
                sent.append(k)
        for k in (3, 4):
            st.send(*frames[k], retry=False if still else None)
            sent.append(k)
        st.close()
        r = c.get_trajectory("w", include_pairs=True)
        assert [p.step for p in r.pairs] == list(range(len(sent))) == list(range(5))
        got = np.array(srv.scorer.store.read_rows("obs", srv.scorer.pairs.trajs["w"].rows))[:, 0]
        assert got.tolist() == [frames[k][0][0] for k in sent]
    finally:
        held.release()
        c.close()
        if srv is not None:
            srv.close()


def test_a_station_that_gives_up_under_back_pressure_raises_connection_error(artefacts, tmp_path):
    """Giving up raised the last grpc.RpcError (RESOURCE_EXHAUSTED: every stream slot taken) where the README
    and the docstring promise ConnectionError once it gives up (a review)."""
    from qoq.client import Backoff

    srv = InProcess(artefacts.index, tmp_path / "store", max_workers=1)
    try:
        holder = srv.client.open("holder")  # the one stream slot
        holder.send([0.0] * OBS_DIM, [0.0] * ACT_DIM)
        st = srv.client.station("w", ack_timeout=0.3, backoff=Backoff(initial=0.05, give_up_after=0.6))
        with pytest.raises(ConnectionError, match="gave up after 0.6 s without progress: the server answered "
                                                  "RESOURCE_EXHAUSTED"):
            st.send([0.0] * OBS_DIM, [0.0] * ACT_DIM)
        holder.close()
        assert st.send([0.0] * OBS_DIM, [0.0] * ACT_DIM).step == 0  # (withdrawn: sent again, once the slot is free)
    finally:
        srv.close()


def _refusals_recorded_batcher_held(sc) -> tuple[list[str], list]:
    """The queue's back-pressure refusals, recorded; the batcher held (featurize lock taken) on another
    trajectory's pair, so the queue fills; returns the refusals and that pair's futures."""
    refusals: list[str] = []
    refusal = sc._queue.refusal

    def recorded(*a):
        why = refusal(*a)
        if why is not None:
            refusals.append(why)
        return why
    sc._queue.refusal = recorded
    sc.featurize_lock.acquire()
    first = sc.submit([("first", 0, np.zeros(OBS_DIM, np.float32), np.zeros(ACT_DIM, np.float32))])
    deadline = time.monotonic() + 30
    while len(sc._queue) and time.monotonic() < deadline:  # (taken: the batcher waits for the featurizer)
        time.sleep(0.01)
    return refusals, first


def test_a_station_fits_its_window_to_the_servers_queue_at_its_first_refusal(artefacts, tmp_path):
    """Its window (64) over half a --max-queue 16 server's queue was refused and reconnected again and again
    (progress all the same: 202 vs 359 pairs/s at --max-queue 100, a review); it asks GetInfo at the first
    refusal and keeps to 8 from then on."""
    from qoq.client import Backoff

    srv = InProcess(artefacts.index, tmp_path / "store", max_queue=16)
    sc = srv.scorer
    frames = [([0.01 * k] * OBS_DIM, [0.0] * ACT_DIM) for k in range(42)]
    try:
        st = srv.client.station("w", backoff=Backoff(initial=0.05, give_up_after=30))
        assert st.window == 64
        refusals, first = _refusals_recorded_batcher_held(sc)
        deadline = time.monotonic() + 30
        for k in range(12):  # (queued; the 9th is refused, its answer to come after the 8 before it)
            st.send_async(*frames[k])
        while not refusals and time.monotonic() < deadline:
            time.sleep(0.01)
        assert refusals and "trajectory w would hold 9" in refusals[0], refusals
        sc.featurize_lock.release()
        first[0].result(30)
        st.flush()
        assert st.window == 8 and st.reconnects >= 1
        before = st.reconnects
        feat = sc.engine.featurize_windows
        sc.engine.featurize_windows = lambda w, a: (time.sleep(0.02), feat(w, a))[1]  # (pairs queue up again)
        for k in range(12, 42):
            st.send_async(*frames[k])
        st.flush()
        assert st.reconnects == before  # (8 in flight: never over half the queue)
        st.finish()
        assert srv.client.get_trajectory("w").trajectory.n_pairs == 42
    finally:
        if sc.featurize_lock.locked():
            sc.featurize_lock.release()
        srv.close()


def test_a_station_resends_no_more_than_its_fitted_window_after_a_refusal(artefacts, tmp_path):
    """At the refusal that fitted its window (64 -> 8), 32 pairs were pending; the reconnect resent all 32 at
    once, over what the server lets one trajectory queue, and was refused (and reconnected) again and again."""
    from qoq.client import Backoff

    srv = InProcess(artefacts.index, tmp_path / "store", max_queue=16)
    sc = srv.scorer
    frames = [([0.01 * k] * OBS_DIM, [0.0] * ACT_DIM) for k in range(40)]
    try:
        st = srv.client.station("w", backoff=Backoff(initial=0.05, give_up_after=30))
        refusals, first = _refusals_recorded_batcher_held(sc)
        deadline = time.monotonic() + 30
        for k in range(40):  # (8 queued, the 9th refused and the call ended: 32 left pending)
            st.send_async(*frames[k])
        while not refusals and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(refusals) == 1, refusals
        feat = sc.engine.featurize_windows
        sc.engine.featurize_windows = lambda w, a: (time.sleep(0.02), feat(w, a))[1]  # (resent pairs queue up)
        sc.featurize_lock.release()
        first[0].result(30)
        st.flush()
        assert st.window == 8
        assert len(refusals) == 1 and st.reconnects == 1, (refusals, st.reconnects)
        st.finish()
        r = srv.client.get_trajectory("w", include_pairs=True)
        assert [p.step for p in r.pairs] == list(range(40))
    finally:
        if sc.featurize_lock.locked():
            sc.featurize_lock.release()
        srv.close()


def test_finish_sends_the_withdrawn_frames_and_giving_up_on_it_is_a_connection_error(artefacts, tmp_path):
    """flush / close / finish waited for the pairs in flight only: a trajectory was finished without the frames
    whose sends had raised (3 of 5 stored), and a finish that gave up raised the last RpcError, not the
    ConnectionError the docstring promises (the diff review)."""
    from server_fixtures import ReservedPort

    from qoq.client import Backoff, connect

    held = ReservedPort()  # a port nothing listens on yet (held until the server binds it)
    port = held.port
    c = connect(f"127.0.0.1:{port}", wait_ready=None)
    frames = [([float(k)] * OBS_DIM, [0.0] * ACT_DIM) for k in range(5)]
    st = c.station("f", ack_timeout=0.3, backoff=Backoff(initial=0.05, give_up_after=0.6))
    srv = None
    try:
        with pytest.raises(ConnectionError, match="gave up finishing after 0.6 s: the server answered UNAVAILABLE"):
            c.station("nothing", backoff=Backoff(initial=0.05, give_up_after=0.6)).finish()
        for k in range(2):
            with pytest.raises(ConnectionError):
                st.send(*frames[k])  # (the server is down: both withdrawn)
        held.release()
        srv = InProcess(artefacts.index, tmp_path / "store", port=port)
        grpc.channel_ready_future(c.channel).result(30)  # (its reconnect backoff, up to 2 s, outlasts give_up_after)
        r = st.finish()
        assert r.trajectory.n_pairs == 2
        got = np.array(srv.scorer.store.read_rows("obs", srv.scorer.pairs.trajs["f"].rows))[:, 0]
        assert got.tolist() == [0.0, 1.0]
    finally:
        held.release()
        c.close()
        if srv is not None:
            srv.close()


def _request_threads() -> list[str]:
    """Threads of grpc waiting in a sync stream's request queue (qoq.client.api._requests)."""
    import sys

    return [str(tid) for tid, frame in sys._current_frames().items()
            if any(f.f_code.co_name == "_requests" and f.f_code.co_filename.endswith("api.py")
                   for f in _stack(frame))]


def _stack(frame):
    while frame is not None:
        yield frame
        frame = frame.f_back


@pytest.mark.parametrize("aio_server", [False, True], ids=["sync", "aio"])
def test_streams_dropped_unclosed_or_open_when_their_client_closes_free_their_server_slots(artefacts, tmp_path,
                                                                                         aio_server):
    """A stream object dropped without close / cancel (an exception path outside `with`) held its call -- a
    server stream slot -- until the 4 h deadline, and 3 client threads: 4 of them locked a --workers 4 server
    (RESOURCE_EXHAUSTED); a client closed under an open stream left grpc's request thread waiting for good
    (a sync/aio hunt). Both clients' dropped streams are cancelled now."""
    import asyncio
    import gc

    from qoq.client import aio, connect

    s = InProcess(artefacts.index, tmp_path / "store", aio=aio_server, max_workers=4)
    try:
        for i in range(4):
            st = s.client.open(f"dropped{i}")
            st.send(*OK)
            del st
        gc.collect()

        def when_a_slot_is_free(fn):  # (the server frees a dropped stream's slot when its cancel arrives: soon,
            deadline = time.monotonic() + 10  # not at once on a starved machine; before, after the 4 h deadline)
            while True:
                try:
                    return fn()
                except grpc.RpcError as e:
                    if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
        assert when_a_slot_is_free(lambda: s.client.open("next").send(*OK).n_pairs) == 1  # (4 streams were open)
        s.client.open("sent_then_dropped").send_async(*OK)  # (collected at once: a half-close, not a cancel)
        gc.collect()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                if s.client.get_trajectory("sent_then_dropped").trajectory.n_pairs == 1:
                    break
            except Exception:  # noqa: BLE001 -- NOT_FOUND until it is stored
                time.sleep(0.1)
        assert s.client.get_trajectory("sent_then_dropped").trajectory.n_pairs == 1  # what it sent is stored

        async def go():
            async with await aio.connect(s.addr) as c:
                for i in range(4):
                    st = c.open(f"adropped{i}")
                    await st.send(*OK)
                    del st
                gc.collect()
                deadline = time.monotonic() + 10
                while True:  # (as above)
                    try:
                        return (await c.open("anext").send(*OK)).n_pairs
                    except grpc.aio.AioRpcError as e:
                        if e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or time.monotonic() > deadline:
                            raise
                        await asyncio.sleep(0.1)

        assert asyncio.run(asyncio.wait_for(go(), 60)) == 1
        for i in range(4):
            c = connect(s.addr)
            c.open(f"closed{i}").send(*OK)
            c.close()  # (its stream still open)
        deadline = time.monotonic() + 10
        while _request_threads() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _request_threads()
    finally:
        s.close()
