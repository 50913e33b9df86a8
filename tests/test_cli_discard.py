"""``qoq discard``: takes thrown away on a real server on localhost, each said; an unknown id fails alone."""
from __future__ import annotations

import subprocess
import sys

import grpc
import pytest

from server_fixtures import InProcess, artefacts  # noqa: F401

NO_TORCH = ("import runpy, sys; sys.modules['torch'] = None; sys.argv[0] = 'qoq'; "
            "runpy.run_module('qoq.cli', run_name='__main__', alter_sys=True)")


@pytest.fixture
def live(artefacts, tmp_path):  # noqa: F811
    s = InProcess(artefacts.index, tmp_path / "store", aio=True)
    try:
        for t in artefacts.trajectories[:4]:
            with s.client.open(t.trajectory_id) as traj:
                for o, a in zip(t.obs, t.action):
                    traj.send(o, a)
                traj.finish()
        t = artefacts.trajectories[4]
        s.open_take = s.client.open(t.trajectory_id)
        for o, a in zip(t.obs[:3], t.action[:3]):
            s.open_take.send(o, a)
        yield s
    finally:
        s.close()


def _discard(addr, *args, stdin=None):
    return subprocess.run([sys.executable, "-c", NO_TORCH, "discard", "--server", addr, *args], input=stdin,
                          capture_output=True, text=True, timeout=60)


def test_discard_says_what_it_threw_away_and_goes_on_past_an_unknown_id(live, artefacts):  # noqa: F811
    ids = [t.trajectory_id for t in artefacts.trajectories[:5]]
    before = {r.trajectory_id: r for r in live.client.ranking()}
    r = _discard(live.addr, ids[0], "no_such_take", ids[4])
    assert r.returncode == 2, r.stderr
    out = r.stdout.splitlines()
    assert out[0].startswith(f"discarded {ids[0]}: {len(artefacts.trajectories[0])} pairs, finished, score "
                             f"{before[ids[0]].score:+.5f}, was rank {before[ids[0]].rank}; now 4 trajectories ranked")
    assert out[1].startswith(f"discarded {ids[4]}: 3 pairs, still open (idle ")
    assert "s): its station's next pair is refused" in out[1]
    assert "now 3 trajectories ranked, budget 1" in out[1]
    assert "no_such_take: server answered NOT_FOUND" in r.stderr
    assert {t.trajectory_id for t in live.client.ranking()} == set(ids[1:4])
    for tid in (ids[0], ids[4]):
        with pytest.raises(grpc.RpcError) as e:
            live.client.get_trajectory(tid)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
    again = _discard(live.addr, ids[0])  # (a second discard: said, nothing else changes)
    assert again.returncode == 2 and "NOT_FOUND" in again.stderr and len(live.client.ranking()) == 3


def test_ids_from_a_file_or_stdin_each_once(live, artefacts, tmp_path):  # noqa: F811
    ids = [t.trajectory_id for t in artefacts.trajectories[:3]]
    f = tmp_path / "bad_takes.txt"
    f.write_text(f"# takes the operator flagged\n{ids[0]}\n\n  {ids[1]}  \n{ids[0]}\n")
    r = _discard(live.addr, "--from", str(f))
    assert r.returncode == 0, r.stderr
    assert [ln.split(":")[0] for ln in r.stdout.splitlines()] == [f"discarded {ids[0]}", f"discarded {ids[1]}"]
    r = _discard(live.addr, "--from", "-", stdin=f"{ids[2]}\n")
    assert r.returncode == 0 and r.stdout.startswith(f"discarded {ids[2]}:"), r.stderr


def test_no_ids_or_an_unreadable_file_is_refused_before_the_server_is_asked(tmp_path):
    for args, said in (([], "name the trajectory ids to discard"),
                       (["--from", str(tmp_path / "none.txt")], "No such file or directory")):
        r = _discard("127.0.0.1:1", *args)
        assert r.returncode == 2 and said in r.stderr and "no QoQ server answering" not in r.stderr, r.stderr


def test_open_takes_idle_over_a_time_are_found_and_a_dry_run_discards_nothing(live, artefacts):  # noqa: F811
    """A station that stopped sending left its take open for good, in the ranking and the budget: the server says
    how long each open take has been idle, and --idle-over finds them (the open take here is 3 pairs in; another
    one keeps sending while the commands run and is kept)."""
    import re
    import threading
    import time

    time.sleep(2.5)
    t = artefacts.trajectories[5]
    fresh, stop = live.client.open(t.trajectory_id), threading.Event()

    def record():  # (a pair every 0.1 s: never idle for long)
        step = 0
        while not stop.is_set():
            fresh.send(t.obs[step % len(t)], t.action[step % len(t)])
            step += 1
            time.sleep(0.1)
    th = threading.Thread(target=record, daemon=True)
    th.start()
    try:
        time.sleep(0.3)
        stale = artefacts.trajectories[4].trajectory_id
        entries = {e.trajectory_id: e for e in live.client.ranking()}
        assert entries[stale].idle_s > 2.5 and entries[t.trajectory_id].idle_s < 1.0
        assert all(e.idle_s == 0.0 for e in entries.values() if e.finished)
        assert live.client.get_trajectory(stale).trajectory.idle_s > 2.5

        r = _discard(live.addr, "--idle-over", "2", "--dry-run")
        assert r.returncode == 0, r.stderr
        assert re.fullmatch(rf"would discard {stale}: 3 pairs, still open \(idle [2-9]s\): .*\n", r.stdout), r.stdout
        assert len(live.client.ranking()) == 6  # (nothing discarded)
        top = subprocess.run([sys.executable, "-c", NO_TORCH, "top", "--server", live.addr], capture_output=True,
                             text=True, timeout=60)
        assert re.search(rf" [2-9]s  [ *]  {stale}$", top.stdout, re.M), top.stdout

        r = _discard(live.addr, "--idle-over", "2")
        assert r.returncode == 0 and r.stdout.startswith(f"discarded {stale}:"), r.stderr
        assert {e.trajectory_id for e in live.client.ranking()} == \
            {x.trajectory_id for x in artefacts.trajectories[:4]} | {t.trajectory_id}
        r = _discard(live.addr, "--idle-over", "60")
        assert r.returncode == 0 and r.stdout == "no open take has been idle over 60 s\n", r.stdout
    finally:
        stop.set()
        th.join(10)
        fresh.close()
