"""TrajectoryScore.idle_s: an open trajectory's time since the server stored its last pair (a station that stopped
sending), 0 for a finished one; counted from the start for pairs an earlier run stored. Both servers."""
from __future__ import annotations

import time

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
    assert listed[a.trajectory_id].idle_s == 0.0 and listed[a.trajectory_id].finished
    assert 0.6 <= listed[b.trajectory_id].idle_s < 30
    got = c.get_trajectory(b.trajectory_id).trajectory.idle_s
    assert got >= listed[b.trajectory_id].idle_s
    open_.send(b.obs[1], b.action[1])  # (a stored pair: idle again from now)
    assert c.get_trajectory(b.trajectory_id).trajectory.idle_s < 0.5
    open_.close()


def test_after_a_restart_idle_counts_from_the_start(artefacts, tmp_path):  # noqa: F811
    b = artefacts.trajectories[1]
    s = InProcess(artefacts.index, tmp_path / "store")
    st = s.client.open(b.trajectory_id)
    st.send(b.obs[0], b.action[0])
    st.close()
    time.sleep(0.8)
    s.close()
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        idle = s.client.get_trajectory(b.trajectory_id).trajectory.idle_s
        assert 0.0 < idle < 0.8  # (the earlier run's time is not known: since this server started)
    finally:
        s.close()
