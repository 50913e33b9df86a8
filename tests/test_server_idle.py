"""TrajectoryScore.idle_s: an open trajectory's time since the server stored its last pair (a station that stopped
sending), 0 for a finished one; counted from the start for pairs an earlier run stored. Both servers."""
from __future__ import annotations

import math
import threading
import time

import grpc
import pytest

from server_fixtures import InProcess, artefacts, server  # noqa: F401


def test_idle_time_of_open_trajectories(server, artefacts, tmp_path):  # noqa: F811
    a, b = artefacts.trajectories[:2]
    c = server.client
    with c.open(a.trajectory_id) as s:
        for o, act in zip(a.obs, a.action):
            s.send(o, act)
        s.finish()
    open_ = c.open(b.trajectory_id)
    open_.send(b.obs[0], b.action[0])
    time.sleep(0.6)
    listed = {e.trajectory_id: e for e in c.ranking()}
    assert not listed[a.trajectory_id].HasField("idle_s") and listed[a.trajectory_id].finished
    assert 0.6 <= listed[b.trajectory_id].idle_s < 30
    got = c.get_trajectory(b.trajectory_id).trajectory.idle_s
    assert got >= listed[b.trajectory_id].idle_s
    open_.send(b.obs[1], b.action[1])  # (a stored pair: idle again from now)
    assert c.get_trajectory(b.trajectory_id).trajectory.idle_s < 0.5
    open_.close()


def test_idle_time_outlives_a_restart_but_not_the_time_the_server_was_down(artefacts, tmp_path):  # noqa: F811
    """activity.json keeps each open take's idle time at close: after a restart it goes on from there (a
    discard --idle-over right after a nightly restart found nothing), the downtime left out (no station could
    send); a finished take is not in it."""
    import json

    from qoq.server.activity import FILE

    a, b = artefacts.trajectories[:2]
    s = InProcess(artefacts.index, tmp_path / "store")
    with s.client.open(a.trajectory_id) as done:
        done.send(a.obs[0], a.action[0])
        done.finish()
    st = s.client.open(b.trajectory_id)
    st.send(b.obs[0], b.action[0])
    st.close()
    time.sleep(1.0)
    s.close()
    kept = {k: v[0] for k, v in json.loads((tmp_path / "store" / FILE).read_text())["open"].items()}
    assert list(kept) == [b.trajectory_id] and 1.0 <= kept[b.trajectory_id] < 5
    time.sleep(1.5)  # (down)
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        idle = s.client.get_trajectory(b.trajectory_id).trajectory.idle_s
        assert kept[b.trajectory_id] <= idle < kept[b.trajectory_id] + 1.5, idle
        code, _ = _refused(lambda: s.client.discard(b.trajectory_id, if_idle_over_s=idle + 30))
        assert code == grpc.StatusCode.FAILED_PRECONDITION
        assert s.client.discard(b.trajectory_id, if_idle_over_s=0.5).n_pairs == 1  # (idle over it: by the earlier run)
    finally:
        s.close()
    assert json.loads((tmp_path / "store" / FILE).read_text())["open"] == {}


def test_a_take_that_got_pairs_after_the_last_write_counts_from_the_start(artefacts, tmp_path):  # noqa: F811
    """A crash within 30 s of a pair: the file's idle time is from before that pair (the log brings the pair
    back), so the take read idle for long and a conditional discard threw away a take being recorded."""
    b = artefacts.trajectories[1]
    s = InProcess(artefacts.index, tmp_path / "store")
    st = s.client.open(b.trajectory_id)
    st.send(b.obs[0], b.action[0])
    time.sleep(1.2)
    s.scorer.store.activity.maybe_write(time.monotonic(), force=True)  # (a periodic write: idle 1.2 s, 1 pair)
    st.send(b.obs[1], b.action[1])  # (then a pair, and a crash before the next write)
    st.close()
    s.scorer.store.activity = None
    s.close()
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        assert s.client.get_trajectory(b.trajectory_id).trajectory.idle_s < 1.0
        code, _ = _refused(lambda: s.client.discard(b.trajectory_id, if_idle_over_s=1.0))
        assert code == grpc.StatusCode.FAILED_PRECONDITION
    finally:
        s.close()


def test_an_unreadable_activity_file_is_said_and_idle_counts_from_the_start(artefacts, tmp_path, caplog):  # noqa: F811
    import logging

    from qoq.server.activity import FILE

    b = artefacts.trajectories[1]
    s = InProcess(artefacts.index, tmp_path / "store")
    st = s.client.open(b.trajectory_id)
    st.send(b.obs[0], b.action[0])
    st.close()
    time.sleep(0.8)
    s.close()
    (tmp_path / "store" / FILE).write_text('{"format": "qoq.activity/1", "open": {')
    with caplog.at_level(logging.WARNING, logger="qoq.server.activity"):
        s = InProcess(artefacts.index, tmp_path / "store")
    try:
        assert "idle times count from this start" in caplog.text
        assert 0.0 < s.client.get_trajectory(b.trajectory_id).trajectory.idle_s < 0.8
    finally:
        s.close()


def test_a_running_server_records_idle_times_every_so_often(artefacts, tmp_path, monkeypatch):  # noqa: F811
    """A crash loses at most the last EVERY_S of them: the fold thread writes the file while the server runs."""
    import json

    from qoq.server import activity

    monkeypatch.setattr(activity, "EVERY_S", 0.2)
    b = artefacts.trajectories[1]
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        st = s.client.open(b.trajectory_id)
        st.send(b.obs[0], b.action[0])
        path = tmp_path / "store" / activity.FILE
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                if json.loads(path.read_text())["open"].get(b.trajectory_id, [0])[0] > 0.5:
                    break
            except (OSError, ValueError):
                pass
            time.sleep(0.1)
        assert json.loads(path.read_text())["open"][b.trajectory_id][0] > 0.5
        st.close()
    finally:
        s.close()


def _refused(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as e:
        call()
    return e.value.code(), e.value.details()


def test_a_conditional_discard_takes_only_a_take_still_idle_as_the_server_takes_it(server, artefacts):  # noqa: F811
    """DiscardTrajectory(if_idle_over_s): a take that got a pair since the caller looked, or was finished, is kept
    (FAILED_PRECONDITION, nothing changed); a bad threshold is INVALID_ARGUMENT; an idle one goes."""
    a, b = artefacts.trajectories[:2]
    c = server.client
    with c.open(a.trajectory_id) as s:
        s.send(a.obs[0], a.action[0])
        s.finish()
    take = c.open(b.trajectory_id)
    take.send(b.obs[0], b.action[0])
    code, why = _refused(lambda: c.discard(b.trajectory_id, if_idle_over_s=30))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "not over 30 s" in why, why
    code, why = _refused(lambda: c.discard(a.trajectory_id, if_idle_over_s=0.1))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "is finished" in why, why
    for bad in (-1.0, math.inf, math.nan):
        assert _refused(lambda: c.discard(b.trajectory_id, if_idle_over_s=bad))[0] == grpc.StatusCode.INVALID_ARGUMENT
    assert len(c.ranking()) == 2
    take.send(b.obs[1], b.action[1])  # (its station goes on: still taken)
    time.sleep(0.5)
    r = c.discard(b.trajectory_id, if_idle_over_s=0.3)
    assert r.n_pairs == 2 and [t.trajectory_id for t in c.ranking()] == [a.trajectory_id]
    take.close()


def test_a_take_whose_pair_is_queued_is_not_idle(artefacts, tmp_path):  # noqa: F811
    """A pair received but not yet stored (a slow featurizer, a long queue) is its station sending: the take
    reads 0 s idle, and a conditional discard keeps it (one earlier read idle and was thrown away with the pair
    its station had just been acknowledged)."""
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        b = artefacts.trajectories[1]
        c = s.client
        c.score_pairs([(b.trajectory_id, 0, b.obs[0], b.action[0])])
        eng = s.scorer.engine
        slow, release = eng.featurize_windows, threading.Event()
        eng.featurize_windows = lambda *x, **k: (release.wait(30), slow(*x, **k))[1]
        time.sleep(0.5)
        got: dict = {}
        th = threading.Thread(target=lambda: got.setdefault(
            "r", c.score_pairs([(b.trajectory_id, 1, b.obs[1], b.action[1])])[0]), daemon=True)
        th.start()
        t = s.scorer.pairs.trajs[b.trajectory_id]
        deadline = time.monotonic() + 10
        while t.next_step <= t.n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert t.next_step > t.n  # (queued, not stored)
        assert c.get_trajectory(b.trajectory_id).trajectory.idle_s == 0.0
        assert {e.trajectory_id: e.idle_s for e in c.ranking()}[b.trajectory_id] == 0.0
        code, why = _refused(lambda: c.discard(b.trajectory_id, if_idle_over_s=0.2))
        assert code == grpc.StatusCode.FAILED_PRECONDITION and "queued" in why, why
        release.set()
        th.join(30)
        assert got["r"].n_pairs == 2 and c.get_trajectory(b.trajectory_id).trajectory.n_pairs == 2
    finally:
        s.close()


def test_a_users_folder_holding_an_activity_json_is_not_a_store(tmp_path):
    """(A common file name: a folder holding one of the user's was taken for a store, and the file replaced.)"""
    from qoq.indexer.errors import InvalidInput
    from qoq.server.storedir import refuse_foreign

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "activity.json").write_text('{"steps": 12000}')
    with pytest.raises(InvalidInput, match="not a QoQ pair store"):
        refuse_foreign(mine)
