"""``qoq top --out FILE``: the live ranking written as the table ``qoq rank --out`` writes, against a real
server on localhost; the file checks come before any server is asked; no torch on the station."""
from __future__ import annotations

import csv
import subprocess
import sys
import time

import pytest

from server_fixtures import InProcess, artefacts  # noqa: F401

QOQ = [sys.executable, "-m", "qoq.cli"]


@pytest.fixture
def live(artefacts, tmp_path):  # noqa: F811
    """A server holding every archive trajectory finished, and one more still being recorded."""
    s = InProcess(artefacts.index, tmp_path / "store", aio=True)
    try:
        for t in artefacts.trajectories:
            with s.client.open(t.trajectory_id) as traj:
                for o, a in zip(t.obs, t.action):
                    traj.send(o, a)
                traj.finish()
        t = artefacts.trajectories[0]
        still = s.client.open("still_recording")
        for o, a in zip(t.obs[:3], t.action[:3]):
            still.send(o, a)
        yield s
        still.close()
    finally:
        s.close()


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_the_file_holds_the_servers_whole_ranking_as_qoq_rank_writes_it(live, artefacts, tmp_path):  # noqa: F811
    from qoq.indexer.formats.scores import TABLE_COLUMNS

    out = tmp_path / "live.csv"
    r = subprocess.run([*QOQ, "top", "--server", live.addr, "--out", str(out)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    want = live.client.ranking()
    rows = _rows(out)
    assert list(rows[0]) == list(TABLE_COLUMNS)
    assert len(rows) == len(artefacts.trajectories) + 1 > 20 // 3  # every one, not the 20 shown
    assert [row["trajectory_id"] for row in rows] == [t.trajectory_id for t in want]
    for row, t in zip(rows, want):
        assert int(row["rank"]) == t.rank and int(row["n_pairs"]) == t.n_pairs
        assert float(row["score"]) == pytest.approx(t.score, abs=1e-8)
        assert row["selected"] == str(int(t.in_budget))
    kept = sum(t.in_budget for t in want)
    assert 0 < kept < len(want)
    assert f"wrote {len(want)} to {out} ({kept} in the budget); 1 still being recorded" in r.stdout

    # finished only: the open take is left out, ranks stay those of the whole ranking; the file is replaced
    r = subprocess.run([*QOQ, "top", "--server", live.addr, "--out", str(out), "--finished-only", "-n", "3"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = _rows(out)
    finished = [t for t in want if t.finished][:3]
    assert [(row["trajectory_id"], int(row["rank"])) for row in rows] == [(t.trajectory_id, t.rank) for t in finished]
    assert "still being recorded" not in r.stdout


def test_parquet_reads_back_the_same(live, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "live.parquet"
    r = subprocess.run([*QOQ, "top", "--server", live.addr, "--out", str(out)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    table = pq.read_table(out).to_pydict()
    want = live.client.ranking()
    assert table["trajectory_id"] == [t.trajectory_id for t in want]
    assert table["selected"] == [t.in_budget for t in want]


@pytest.mark.parametrize("what", ["a user's file", "a folder", "another suffix"])
def test_a_path_it_may_not_write_is_refused_before_the_server_is_asked(tmp_path, what):
    out = {"a user's file": tmp_path / "notes.csv", "a folder": tmp_path, "another suffix": tmp_path / "r.txt"}[what]
    if what == "a user's file":
        out.write_text("my notes\n")
    t0 = time.monotonic()
    r = subprocess.run([*QOQ, "top", "--server", "127.0.0.1:1", "--out", str(out)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "qoq top: error:" in r.stderr, r.stderr
    assert "no QoQ server answering" not in r.stderr and time.monotonic() - t0 < 8  # (no 10 s wait first)
    assert {"a user's file": "not a scores table QoQ wrote", "a folder": "is a directory",
            "another suffix": "must end in .csv or .parquet"}[what] in r.stderr
    if what == "a user's file":
        assert out.read_text() == "my notes\n"


def test_a_station_without_torch_writes_the_ranking(live, tmp_path):
    out = tmp_path / "r.csv"
    boot = ("import runpy, sys; sys.modules['torch'] = None; sys.argv[0] = 'qoq'; "
            "runpy.run_module('qoq.cli', run_name='__main__', alter_sys=True)")
    r = subprocess.run([sys.executable, "-c", boot, "top", "--server", live.addr, "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert len(_rows(out)) == len(live.client.ranking())


def _watching(live, out) -> tuple[subprocess.Popen, float]:
    """``qoq top --out OUT --watch 0.3`` once it has written OUT, and the tests' deadline."""
    p = subprocess.Popen([*QOQ, "top", "--server", live.addr, "--out", str(out), "--watch", "0.3"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not out.exists() and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.1)
    return p, deadline


def test_a_watch_rewrites_the_file_as_the_ranking_changes(live, artefacts, tmp_path):  # noqa: F811
    out = tmp_path / "r.csv"
    p, deadline = _watching(live, out)
    try:
        n = len(_rows(out))
        t = artefacts.trajectories[1]
        with live.client.open("recorded_meanwhile") as traj:
            for o, a in zip(t.obs, t.action):
                traj.send(o, a)
            traj.finish()
        while time.monotonic() < deadline and len(_rows(out)) == n:
            time.sleep(0.1)
        assert "recorded_meanwhile" in {row["trajectory_id"] for row in _rows(out)}
        assert len(_rows(out)) == n + 1
    finally:
        p.terminate()
        stdout, _ = p.communicate(timeout=30)
    assert stdout.count(f"to {out}") >= 2


def test_a_watch_leaves_a_users_file_put_at_the_path_meanwhile(live, tmp_path):
    """The path was checked once, at the start: a file a user put there during the watch was replaced."""
    out = tmp_path / "r.csv"
    p, _ = _watching(live, out)
    try:
        out.write_text("my notes\n")
        time.sleep(1.5)  # (several refreshes)
        assert out.read_text() == "my notes\n"
    finally:
        p.terminate()
        _, stderr = p.communicate(timeout=30)
    assert "not a scores table QoQ wrote" in stderr and "(again in 0.3 s)" in stderr
