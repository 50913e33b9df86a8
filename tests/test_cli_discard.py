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
        assert not any(e.HasField("idle_s") for e in entries.values() if e.finished)
        assert live.client.get_trajectory(stale).trajectory.idle_s > 2.5

        r = _discard(live.addr, "--idle-over", "2", "--dry-run")
        assert r.returncode == 0, r.stderr
        assert re.fullmatch(rf"would discard {stale}: 3 pairs, still open \(idle [2-9]s\): .*\n", r.stdout), r.stdout
        assert len(live.client.ranking()) == 6  # (nothing discarded)
        top = subprocess.run([sys.executable, "-c", NO_TORCH, "top", "--server", live.addr], capture_output=True,
                             text=True, timeout=60)
        assert re.search(rf" [2-9]s  [ *]  peer:\S+  {stale}$", top.stdout, re.M), top.stdout  # (its station, then it)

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


class _Refusal(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode, details: str = "refused") -> None:
        self._code, self._details = code, details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


class _FakeServer:
    """The client calls qoq discard makes, answered from a table (what a real server cannot be made to do on
    cue: change between the ranking and the discard, fail the ranking alone, predate idle_s)."""

    def __init__(self, listed, now=None, ranking_fails=None, refuse=None) -> None:
        from qoq.proto.qoq.v1 import qoq_pb2 as pb

        self.pb, self.listed, self.now = pb, listed, now or {t.trajectory_id: t for t in listed}
        self.ranking_fails, self.refuse, self.calls = ranking_fails, refuse or {}, []

    def ranking(self):
        if self.ranking_fails:
            raise _Refusal(self.ranking_fails)
        return self.listed

    def get_trajectory(self, tid):
        return self.pb.GetTrajectoryResponse(trajectory=self.now.get(tid) or self.pb.TrajectoryScore(trajectory_id=tid))

    def discard(self, tid, if_idle_over_s=0.0):
        self.calls.append((tid, if_idle_over_s))
        if tid in self.refuse:
            raise _Refusal(*self.refuse[tid])
        return self.pb.DiscardTrajectoryResponse(trajectory_id=tid, n_pairs=3, n_trajectories=1, budget=1)

    def close(self) -> None:
        pass


def _take(tid: str, idle: float | None, finished: bool = False):
    from qoq.proto.qoq.v1 import qoq_pb2 as pb

    return pb.TrajectoryScore(trajectory_id=tid, n_pairs=3, rank=1, finished=finished, idle_s=idle)


def _run_fake(monkeypatch, capsys, fake, *args) -> tuple[int, str, str]:
    from qoq.cli import connection
    from qoq.cli.main import main

    monkeypatch.setattr(connection, "connect", lambda a: fake)
    rc = main(["discard", "--server", "127.0.0.1:1", *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_named_ids_go_whatever_their_idle_time_and_idle_ones_only_if_still_idle(monkeypatch, capsys):
    fake = _FakeServer([_take("named", 100.0), _take("stale", 100.0), _take("busy", 50.0), _take("done", None, True)],
                       refuse={"busy": (grpc.StatusCode.FAILED_PRECONDITION,
                                        "trajectory 'busy' has been idle 0.2 s, not over 10 s")})
    rc, out, err = _run_fake(monkeypatch, capsys, fake, "named", "--idle-over", "10")
    assert rc == 0, err
    assert fake.calls == [("named", 0.0), ("busy", 10.0), ("stale", 10.0)]  # (named first, then idle ones by id)
    assert out.splitlines()[1] == "kept busy: trajectory 'busy' has been idle 0.2 s, not over 10 s"
    assert [ln.split(":")[0] for ln in out.splitlines()] == ["discarded named", "kept busy", "discarded stale"]


def test_a_failed_ranking_leaves_the_named_ids_to_go_on_or_says_they_were_not_tried(monkeypatch, capsys):
    fake = _FakeServer([], {"x": _take("x", 1.0)}, ranking_fails=grpc.StatusCode.INTERNAL)
    rc, out, err = _run_fake(monkeypatch, capsys, fake, "x", "--idle-over", "10")
    assert rc == 2 and "the ranking (for --idle-over): server answered INTERNAL" in err
    assert fake.calls == [("x", 0.0)] and out.startswith("discarded x:")
    fake = _FakeServer([], ranking_fails=grpc.StatusCode.UNAVAILABLE)
    rc, out, err = _run_fake(monkeypatch, capsys, fake, "x", "y", "--idle-over", "10")
    assert rc == 2 and "2 more not tried" in err and fake.calls == []


def test_idle_over_refuses_a_server_that_does_not_report_idle_times(monkeypatch, capsys):
    """A server from before idle_s: every open take reads 0 s idle, which said 'nothing idle' with exit 0."""
    fake = _FakeServer([_take("x", None), _take("y", None, True)])
    rc, out, err = _run_fake(monkeypatch, capsys, fake, "--idle-over", "10")
    assert rc == 2 and "does not report idle times" in err and fake.calls == [] and out == ""
    rc, out, err = _run_fake(monkeypatch, capsys, fake, "--idle-over", "10", "--dry-run", "x")
    assert rc == 2 and fake.calls == []
