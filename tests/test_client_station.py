"""The client runs without torch; the CLI replays an archive; reflection and health answer."""
from __future__ import annotations

import subprocess
import sys
import time


from server_fixtures import artefacts, server  # noqa: F401


def test_client_and_station_commands_import_no_torch():
    code = ("import sys; from qoq.cli.main import build_parser; build_parser(); import qoq.client, qoq.client.archive, qoq.client.aio, qoq.client.replay; "
            "import qoq.cli.serving; assert 'torch' not in sys.modules, 'torch imported'; "
            "assert not any(m.startswith(('qoq.indexer', 'qoq.server')) for m in sys.modules)")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_qoq_stream_and_top(server, artefacts):
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "stream", "--server", server.addr, "--archive",
                        str(artefacts.archive), "--hz", "0", "--stations", "3"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "finished: score" in r.stdout and f"{sum(len(t) for t in artefacts.trajectories)} pairs" in r.stdout
    top = subprocess.run([sys.executable, "-m", "qoq.cli", "top", "--server", server.addr, "-n", "3"],
                         capture_output=True, text=True, timeout=60)
    assert top.returncode == 0 and "8 trajectories" in top.stdout
    assert len([ln for ln in top.stdout.splitlines() if ln.strip().startswith(("1 ", "2 ", "3 "))]) == 3


def test_qoq_stream_pipelined_window_stores_every_pair_in_order(server, artefacts):
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "stream", "--server", server.addr, "--archive",
                        str(artefacts.archive), "--hz", "0", "--stations", "2", "--window", "5", "--prefix", "w_"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    n = sum(len(t) for t in artefacts.trajectories)
    assert f"{n} pairs" in r.stdout
    import numpy as np

    from qoq.indexer.engine import Engine

    expect = Engine.load(artefacts.index).score(artefacts.trajectories)["max"]
    got_scores = []
    for t in artefacts.trajectories:
        got = server.client.get_trajectory("w_" + t.trajectory_id, include_pairs=True)
        assert [p.step for p in got.pairs] == list(range(len(t))) and got.trajectory.finished
        got_scores += [p.score for p in got.pairs]
    np.testing.assert_allclose(got_scores, expect, atol=1e-5)  # the same scores as in process
    bad = subprocess.run([sys.executable, "-m", "qoq.cli", "stream", "--server", server.addr, "--archive",
                          str(artefacts.archive), "--window", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--window" in bad.stderr


def test_reflection_and_health(server):
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    h = health_pb2_grpc.HealthStub(server.client.channel).Check(health_pb2.HealthCheckRequest(service=""))
    assert h.status == health_pb2.HealthCheckResponse.SERVING
    stub = reflection_pb2_grpc.ServerReflectionStub(server.client.channel)
    resp = next(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert "qoq.v1.Scoring" in names and "grpc.health.v1.Health" in names


def test_ended_streams_leave_no_request_thread_behind(server):
    """grpc's request thread of a TrajectoryStream waits on its queue until the stream is closed;
    a stream that ended by an error or a cancel left it waiting for ever (one thread per failed demo)."""
    import time
    import traceback

    import grpc
    import pytest

    def waiting() -> int:
        return sum(any(f.name == "_requests" and f.filename.endswith("client/api.py") for f in traceback.extract_stack(fr))
                   for fr in sys._current_frames().values())

    before = waiting()
    for i in range(5):
        st = server.client.open(f"bad{i}")
        with pytest.raises(grpc.RpcError):
            st.send([0.0] * 3, [0.0] * 2)  # wrong obs dim
    for i in range(3):
        with pytest.raises(RuntimeError):
            with server.client.open(f"cancelled{i}") as st:
                st.send([0.0] * 5, [0.0] * 2)
                raise RuntimeError("the station gives up")  # __exit__ cancels the stream
    deadline = time.time() + 10
    while waiting() > before and time.time() < deadline:
        time.sleep(0.05)
    assert waiting() <= before


def test_a_reconnecting_station_sends_each_pair_once(server):
    """A new call resends the pending pairs, the one being sent included: it was then put again
    (every new call sent its first pair twice)."""
    got = []
    submit = server.scorer.submit

    def counting(pairs, *station):
        got.extend(p[1] for p in pairs)
        return submit(pairs, *station)

    server.scorer.submit = counting
    try:
        st = server.client.station("once")
        for _ in range(4):
            st.send([0.0] * 5, [0.0] * 2)
        st.close()
    finally:
        server.scorer.submit = submit
    assert got == [0, 1, 2, 3]


def test_stream_and_rerank_read_archives_with_the_index_observation_keys(tmp_path):
    """agent_pos,state and state,agent_pos have the same dim: qoq stream and RerankArchive read the
    default order and scored wrongly without a word; they now take the index's keys (GetInfo.obs_keys)
    and refuse others."""
    from conftest import synthetic_trajectories
    from server_fixtures import InProcess, train_index_rank
    from test_formats import write_diffusion_policy_zarr

    p = write_diffusion_policy_zarr(tmp_path / "pusht.zarr", synthetic_trajectories(4, t=9), 3)
    ix, want = train_index_rank(tmp_path, p, "agent_pos,state")
    s = InProcess(ix, tmp_path / "store", archive_roots=(str(tmp_path),))
    try:
        assert list(s.client.info().obs_keys) == ["agent_pos", "state"]
        stream = [sys.executable, "-m", "qoq.cli", "stream", "--server", s.addr, "--archive", str(p), "--hz", "0",
                  "--quiet"]
        bad = subprocess.run(stream + ["--obs-keys", "state,agent_pos"], capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and "differs from agent_pos,state" in bad.stderr
        assert s.client.info().n_stored_pairs == 0
        r = subprocess.run(stream, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        got = {t.trajectory_id: t.score for t in s.client.ranking()}
        assert got.keys() == want.keys() and all(abs(got[k] - want[k]) < 1e-6 for k in want)
        rer = s.client.rerank(str(p))
        assert len(rer.ranking) == 4 and all(abs(t.score - want[t.trajectory_id]) < 1e-6 for t in rer.ranking)
    finally:
        s.close()


def test_the_station_reader_reads_a_zipped_store_as_the_directory(tmp_path):
    """A .zarr.zip was read by `qoq rank` but refused by the station reader ("not a zarr store
    directory or .hdf5 file")."""
    import zipfile
    from pathlib import Path

    import numpy as np

    from conftest import synthetic_trajectories
    from qoq.client.archive import read_demos
    from qoq.indexer.storage import read_archive, write_zarr

    d = write_zarr(tmp_path / "a.zarr", synthetic_trajectories(3, t=6))
    z = tmp_path / "a.zarr.zip"
    with zipfile.ZipFile(z, "w") as f:
        for p in sorted(Path(d).rglob("*")):
            if p.is_file():
                f.write(p, p.relative_to(d).as_posix())
    want, got = read_demos(d), read_demos(z)
    assert [t for t, _, _ in got] == [t for t, _, _ in want] == [t.trajectory_id for t in read_archive(z)]
    for (_, o1, a1), (_, o2, a2) in zip(want, got):
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(a1, a2)
    # both readers close the zip, also when they refuse it (a held error's traceback kept the store open)
    import os

    import pytest

    from qoq.client.archive import ArchiveError
    from qoq.indexer.errors import InvalidInput

    def zip_is_open() -> bool:
        fds = Path("/proc/self/fd")
        return os.path.realpath(z) in {os.path.realpath(f) for f in map(str, fds.iterdir()) if os.path.exists(f)}

    if not Path("/proc/self/fd").is_dir():
        pytest.skip("no /proc/self/fd to list open files")
    with pytest.raises(ArchiveError) as e1:
        read_demos(z, obs_keys=["no_such_key"])
    with pytest.raises(InvalidInput) as e2:
        read_archive(z, obs_keys=["no_such_key"])
    assert e1.value and e2.value and not zip_is_open()


def test_replay_streams_every_demo_reports_a_bad_one_and_stops_at_a_fatal_error(artefacts, tmp_path):
    """The replay `qoq stream` and `qoq demo` share (they were two copies of the station loop)."""
    import threading

    import numpy as np

    from qoq.client import connect
    from qoq.client.replay import replay
    from server_fixtures import InProcess

    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        demos = [(f"r{i}", t.obs, t.action) for i, t in enumerate(artefacts.trajectories[:5])]
        demos.insert(2, ("bad", np.zeros((3, 4)), np.zeros((3, 2))))  # obs of 4 values: INVALID_ARGUMENT
        seen, done, lock = [], [], threading.Lock()

        def on_score(k, tid, r):
            with lock:
                seen.append((tid, r.step))

        res = replay(s.client, demos, stations=3, hz=0, window=2, on_score=on_score,
                     on_finish=lambda k, tid, f: done.append((tid, f.trajectory.n_pairs)))
        n = sum(len(t) for t in artefacts.trajectories[:5])
        assert res.finished == 5 and len(res.latencies) == len(seen) == n and res.duplicates == 0
        assert sorted(done) == sorted((f"r{i}", len(t)) for i, t in enumerate(artefacts.trajectories[:5]))
        assert len(res.errors) == 1 and res.errors[0].startswith("bad: server answered INVALID_ARGUMENT")
        assert res.not_streamed == 0
        for tid, _, _ in demos[:2]:  # in order, each step once
            assert [st for t, st in seen if t == tid] == list(range(len(dict((d[0], d) for d in demos)[tid][1])))
        again = replay(s.client, demos[:1], stations=1, hz=0)  # a replay of stored pairs: duplicates
        assert again.duplicates == len(demos[0][1]) and again.finished == 1
    finally:
        s.close()
    tok = tmp_path / "tokens"
    tok.write_text("st good\n")
    s = InProcess(artefacts.index, tmp_path / "store2", tokens=str(tok), client_token="good")
    try:
        intruder = connect(s.addr, "wrong")
        res = replay(intruder, demos, stations=2, hz=0)  # UNAUTHENTICATED: no demo can pass, stop taking them
        intruder.close()
        assert res.finished == 0 and all("UNAUTHENTICATED" in e for e in res.errors)
        assert len(res.errors) <= 2 and res.not_streamed == len(demos) - len(res.errors)
    finally:
        s.close()


def test_qoq_stream_into_a_closed_pipe_still_reports_failed_demos_and_exits_2(artefacts, tmp_path):
    """``qoq stream ... | head -1``: the summary's print raised BrokenPipeError past the per-demo errors,
    which never reached stderr, and the exit status was 1, not the README's 2 for a failed demo."""
    from server_fixtures import InProcess

    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        t = artefacts.trajectories[0]
        s.client.score_pairs([("hp_demo_0", 0, t.obs[0], t.action[0])])
        s.client.discard("hp_demo_0")  # (streaming it is INVALID_ARGUMENT: a discarded id takes no pairs)
        p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "stream", "--server", s.addr, "--archive",
                              str(artefacts.archive), "--stations", "1", "--hz", "40", "--prefix", "hp_"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        first = p.stdout.readline()
        p.stdout.close()  # as `| head -1` does
        err = p.stderr.read()
        assert p.wait(120) == 2, err
    finally:
        s.close()
    assert first.startswith("station") and "qoq stream: error: hp_demo_0" in err and "Traceback" not in err, err


def test_qoq_stream_rides_through_a_server_restart(artefacts, tmp_path):
    """A server stopped mid-replay failed every open demo at once (grpc's words; "N demos not streamed" counted
    only those never started) though a restart was seconds away (a user walkthrough): the replay now waits for
    it as for back-pressure, each demo going on from its first unacknowledged step, every pair stored once."""
    from server_fixtures import InProcess, ReservedPort

    held = ReservedPort()
    port = held.port
    held.release()
    s = InProcess(artefacts.index, tmp_path / "store", port=port)
    p = None
    try:
        p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "stream", "--server", s.addr, "--archive",
                              str(artefacts.archive), "--stations", "2", "--hz", "20"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert p.stdout.readline().startswith("station")  # (streaming)
        s.close()
        time.sleep(1.0)  # (down for a while: the stations' demos fail and wait)
        s = InProcess(artefacts.index, tmp_path / "store", port=port)
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    finally:
        if p is not None and p.poll() is None:
            p.kill()
        s.close()
    n = len(artefacts.trajectories)
    assert f"from {n} of {n} demos" in out and "Traceback" not in err, (out, err)
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        for t in artefacts.trajectories:
            r = s.client.get_trajectory(t.trajectory_id, include_pairs=True)
            assert [q.step for q in r.pairs] == list(range(len(t)))  # (each pair once)
    finally:
        s.close()
