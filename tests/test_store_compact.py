"""``qoq store compact``: a copy of a pair store without its discarded takes' rows, which a server serves as it
served the original (rankings, scores, the open takes going on, validation changes), and ``qoq store info``."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from qoq.cli.main import main
from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput, NotFound
from qoq.indexer.trajectory import Trajectory
from qoq.server.compact import TEMP_SUFFIX, compact
from qoq.server.core import LiveScorer
from qoq.server.exceptions import StoreInUse
from qoq.server.storeinfo import store_info
from server_fixtures import artefacts, artefacts_h3  # noqa: F401


def _submit(sc, t, steps, context=None):
    return [f.result(60) for f in sc.submit([(t.trajectory_id, s, t.obs[s], t.action[s],
                                               *([context] if s == 0 and context is not None else [])) for s in steps])]


def _record(index, store, trajs, history_context=None, open_steps=None):
    """Six takes: three finished, one open (half its pairs, or ``open_steps``), two discarded (one finished first)."""
    sc = LiveScorer(Engine.load(index), str(store))
    try:
        for i, t in enumerate(trajs[:6]):
            steps = range(open_steps or len(t) // 2) if i == 3 else range(len(t))
            _submit(sc, t, steps, history_context if i == 3 else None)
            if i in (0, 1, 2, 5):
                sc.finish(t.trajectory_id)
        sc.discard(trajs[4].trajectory_id)
        sc.discard(trajs[5].trajectory_id)
    finally:
        sc.close()


def _seen(sc, ids):
    ranking, budget, finished, version = sc.ranking()
    rows = [(r.trajectory_id, r.score, r.rank, r.n_pairs, r.trajectory_id in finished) for r in ranking]
    per = {tid: sc.trajectory(tid)[1] for tid in ids}
    return rows, budget, per


def _same_within(x, y, tol):
    (rx, bx, px), (ry, by, py) = x, y
    assert bx == by and [r[:1] + r[2:] for r in rx] == [r[:1] + r[2:] for r in ry]
    np.testing.assert_allclose([r[1] for r in rx], [r[1] for r in ry], rtol=0, atol=tol)
    assert px.keys() == py.keys()
    for tid in px:
        np.testing.assert_allclose(np.array(px[tid]), np.array(py[tid]), rtol=0, atol=tol, err_msg=tid)


def test_a_compacted_store_serves_what_the_original_did_without_the_discarded_rows(artefacts, tmp_path):  # noqa: F811
    trajs = artefacts.trajectories
    _record(artefacts.index, tmp_path / "store", trajs)
    before = store_info(tmp_path / "store")
    gone = len(trajs[4]) + len(trajs[5])
    assert (before.discarded, before.discarded_pairs, before.open, before.finished) == (2, gone, 1, 3)
    assert before.served_by is None and before.validation == {"positive": 2, "negative": 0}

    r = compact(tmp_path / "store", tmp_path / "small")
    assert (r.pairs_before, r.pairs_after, r.dropped_trajectories) == (before.pairs, before.pairs - gone, 2)
    assert r.bytes_after <= r.bytes_before and not r.maxes_recomputed  # (chunks are whole: see the next test)
    after = store_info(tmp_path / "small")
    assert (after.pairs, after.discarded, after.discarded_pairs, after.open, after.finished, after.trajectories) == \
        (before.pairs - gone, 2, 0, 1, 3, 4)
    assert not list(tmp_path.glob(f".*{TEMP_SUFFIX}"))

    kept = [t.trajectory_id for t in trajs[:4]]
    a = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    b = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "small"))
    try:
        assert _seen(a, kept) == _seen(b, kept)
        assert a.ranking()[3] == b.ranking()[3]  # (the maxes' version: the original's page tokens hold on the copy)
        for tid in (trajs[4].trajectory_id, trajs[5].trajectory_id):  # still known as discarded: no pair taken
            with pytest.raises(NotFound, match="was discarded"):
                b.get(tid)
            with pytest.raises(InvalidInput, match="was discarded"):
                _submit(b, trajs[4] if tid == trajs[4].trajectory_id else trajs[5], [0])
        assert b.info()["n_discarded_trajectories"] == 2
        # the open take goes on, and a validation change lands alike on both
        t = trajs[3]
        rest = range(len(t) // 2, len(t))
        got_a, got_b = _submit(a, t, rest), _submit(b, t, rest)
        assert [(x.score, x.running_mean, x.n_pairs) for x in got_a] == [(x.score, x.running_mean, x.n_pairs) for x in got_b]
        for sc in (a, b):
            sc.add_validation("negative", artefacts.negative[0])
            sc.add_validation("positive", stored_id=trajs[0].trajectory_id, validation_id="v-stored")
            sc.finish(t.trajectory_id)
        _same_within(_seen(a, kept), _seen(b, kept), 1e-6)  # (BLAS rounds a product of other shapes otherwise)
    finally:
        a.close()
        b.close()


def test_the_copy_is_smaller_by_the_discarded_rows_chunks(artefacts, tmp_path):  # noqa: F811
    """Chunks hold 1,024 vectors here (1 MB): two discarded takes of about 1,100 pairs each free two of four."""
    from server_fixtures import synth

    takes = synth(3, t=1100, prefix="long")
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        for t in takes:
            _submit(sc, t, range(len(t)))
            sc.finish(t.trajectory_id)
        sc.discard(takes[0].trajectory_id)
        sc.discard(takes[2].trajectory_id)
    finally:
        sc.close()
    info = store_info(tmp_path / "store")
    r = compact(tmp_path / "store", tmp_path / "small")
    assert r.pairs_after == len(takes[1]) and info.discarded_pairs == len(takes[0]) + len(takes[2])
    vectors = [store_info(tmp_path / s).bytes["vector"] for s in ("store", "small")]
    assert vectors[1] < 0.6 * vectors[0], vectors  # (4 chunks of 1,024 rows, then 2)
    assert r.bytes_after < r.bytes_before
    assert 0.8 < info.freed_bytes / (r.bytes_before - r.bytes_after) < 1.2  # (info's estimate)


def test_a_history_policys_open_take_keeps_its_context_and_idle_time(artefacts_h3, tmp_path):  # noqa: F811
    """The open take's context (observations before step 0) and its idle time come along: its next windows
    and its idle time after the compaction are the original's."""
    from qoq.server import activity

    t0 = artefacts_h3.trajectories
    cut = [Trajectory(t.trajectory_id, t.obs[2:], t.action[2:]) for t in t0]
    ctx = t0[3].obs[:2]
    _record(artefacts_h3.index, tmp_path / "store", cut, history_context=ctx, open_steps=1)
    idle = activity.read(tmp_path / "store")
    assert list(idle) == [cut[3].trajectory_id]
    compact(tmp_path / "store", tmp_path / "small")
    assert activity.read(tmp_path / "small") == idle
    assert len(os.listdir(tmp_path / "small" / "contexts")) == 1
    compact(tmp_path / "store", tmp_path / "lost")
    shutil.rmtree(tmp_path / "lost" / "contexts")  # (the check below would pass without the context copied?)
    t = cut[3]
    rest = range(1, len(t))  # (step 1's window of 3 reaches back into the context)
    scores = {}
    for store in ("store", "small", "lost"):
        sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / store))
        try:
            scores[store] = [x.score for x in _submit(sc, t, rest)]
        finally:
            sc.close()
    assert scores["store"] == scores["small"]
    assert scores["store"][0] != scores["lost"][0]
    assert len(os.listdir(tmp_path / "store" / "contexts")) == 1


def test_a_damaged_context_is_copied_as_it_is_not_refused(artefacts_h3, tmp_path):  # noqa: F811
    """A server opens a store with a damaged context file (it is read only where a window needs it): so must a
    compaction, which carries the file over byte for byte."""
    t0 = artefacts_h3.trajectories
    cut = [Trajectory(t.trajectory_id, t.obs[2:], t.action[2:]) for t in t0]
    _record(artefacts_h3.index, tmp_path / "store", cut, history_context=t0[3].obs[:2], open_steps=1)
    (f,) = (tmp_path / "store" / "contexts").iterdir()
    f.write_bytes(f.read_bytes()[:20])
    compact(tmp_path / "store", tmp_path / "small")
    assert (tmp_path / "small" / "contexts" / f.name).read_bytes() == f.read_bytes()


def test_maxes_a_crash_left_behind_the_snapshot_are_computed_again(artefacts, tmp_path, monkeypatch):  # noqa: F811
    """A crash between a validation change's snapshot and the maxes' rewrite: the store's maxes are the old set's.
    A server's start recomputes them; the copy must not take them as the new snapshot's."""
    from qoq.server.store import PairStore

    trajs = artefacts.trajectories
    _record(artefacts.index, tmp_path / "store", trajs)
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        def crash(self, pos, neg):
            raise OSError("killed here")

        monkeypatch.setattr(PairStore, "rewrite_maxes", crash)
        with pytest.raises(Exception):
            sc.add_validation("negative", artefacts.negative[0])
        monkeypatch.undo()
    finally:
        sc.close()
    r = compact(tmp_path / "store", tmp_path / "small")
    assert r.maxes_recomputed
    kept = [t.trajectory_id for t in trajs[:4]]
    seen = []
    for store in ("store", "small"):
        s = LiveScorer(Engine.load(artefacts.index), str(tmp_path / store))
        try:
            assert s.engine.index.n_trajectories("negative") == 1
            seen.append(_seen(s, kept))
        finally:
            s.close()
    _same_within(*seen, 1e-6)  # (recomputed at the original's start, at the compaction for the copy)


def test_refusals_leave_everything_as_it_was(artefacts, tmp_path):  # noqa: F811
    _record(artefacts.index, tmp_path / "store", artefacts.trajectories)
    state = (tmp_path / "store" / "state.json").read_bytes()
    with pytest.raises(InvalidInput, match="inside it"):
        compact(tmp_path / "store", tmp_path / "store" / "sub")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(InvalidInput, match="not an empty folder"):
        compact(tmp_path / "store", tmp_path / "full")
    with pytest.raises(InvalidInput, match="not a QoQ pair store"):
        compact(tmp_path / "full", tmp_path / "x")
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        with pytest.raises(StoreInUse, match="open in another process"):
            compact(tmp_path / "store", tmp_path / "x")
        assert store_info(tmp_path / "store").served_by == str(os.getpid())  # (info reads a served store)
    finally:
        sc.close()
    assert not (tmp_path / "x").exists() and (tmp_path / "full" / "notes.txt").read_text() == "mine"
    assert (tmp_path / "store" / "state.json").read_bytes() == state
    # a temp a killed compaction left is removed; a folder of that name that is not one is refused
    (tmp_path / f".y{TEMP_SUFFIX}").mkdir()
    (tmp_path / f".y{TEMP_SUFFIX}" / "notes.txt").write_text("mine")
    with pytest.raises(InvalidInput, match="in the way"):
        compact(tmp_path / "store", tmp_path / "y")
    (tmp_path / f".y{TEMP_SUFFIX}" / "notes.txt").unlink()
    (tmp_path / f".y{TEMP_SUFFIX}" / "index").mkdir()  # (a removal a kill cut short inside the index: state.json and
    (tmp_path / f".y{TEMP_SUFFIX}" / "state.json").write_text('{"format": "qoq.pair_store/3"}')  # the lock go last)
    compact(tmp_path / "store", tmp_path / "y")
    assert store_info(tmp_path / "y").discarded_pairs == 0 and not (tmp_path / f".y{TEMP_SUFFIX}").exists()


def test_out_paths_are_compared_as_the_folders_they_name(artefacts, tmp_path, monkeypatch):  # noqa: F811
    """A symlink to the store or a .. in a path: the copy went inside the store, and removing the old store, as
    told, removed the copy too; a legitimate ../NEW from inside the store was refused."""
    _record(artefacts.index, tmp_path / "store", artefacts.trajectories)
    (tmp_path / "alias").symlink_to(tmp_path / "store")
    (tmp_path / "other").mkdir()
    for out in (tmp_path / "alias" / "new", tmp_path / "other" / ".." / "store" / "new"):
        with pytest.raises(InvalidInput, match="inside"):
            compact(tmp_path / "store", out)
    with pytest.raises(InvalidInput, match="inside"):
        compact(tmp_path / "other" / ".." / "store", tmp_path / "store" / "new2")
    (tmp_path / "linked").symlink_to(tmp_path / "other")
    with pytest.raises(InvalidInput, match="symbolic link"):
        compact(tmp_path / "store", tmp_path / "linked")
    assert not any((tmp_path / "store").glob("*new*")) and not any((tmp_path / "store").glob(f".*{TEMP_SUFFIX}"))
    monkeypatch.chdir(tmp_path / "store")
    compact(".", "../new3")
    assert store_info(tmp_path / "new3").discarded_pairs == 0
    with pytest.raises(InvalidInput, match="inside the pair store"):  # (inside another store)
        compact(tmp_path / "store", tmp_path / "new3" / "pairs.zarr" / "x")


def test_a_compaction_killed_midway_leaves_nothing_at_out_and_the_next_one_goes_through(artefacts, tmp_path):  # noqa: F811
    import signal
    import subprocess
    import sys

    _record(artefacts.index, tmp_path / "store", artefacts.trajectories)
    code = ("import os, signal, sys; from qoq.server.compact import compact\n"
            "compact(sys.argv[1], sys.argv[2], progress=lambda done, n: os.kill(os.getpid(), signal.SIGKILL))")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "store"), str(tmp_path / "small")], timeout=120)
    assert r.returncode == -signal.SIGKILL
    assert not (tmp_path / "small").exists() and (tmp_path / f".small{TEMP_SUFFIX}" / "lock").exists()
    r = compact(tmp_path / "store", tmp_path / "small")
    assert r.pairs_after == r.pairs_before - len(artefacts.trajectories[4]) - len(artefacts.trajectories[5])
    assert not (tmp_path / f".small{TEMP_SUFFIX}").exists()


def test_cli_info_and_compact(artefacts, tmp_path, capsys):  # noqa: F811
    _record(artefacts.index, tmp_path / "store", artefacts.trajectories)
    assert main(["store", "info", "--store", str(tmp_path / "store")]) == 0
    text = capsys.readouterr().out
    assert "no process here holds it" in text and "2 discarded" in text and "qoq store compact frees little" in text
    assert main(["store", "compact", "--store", str(tmp_path / "store"), "--out", str(tmp_path / "small")]) == 0
    text = capsys.readouterr().out
    assert "59 of 94 stored pairs kept, the 35 stored pairs of 2 discarded trajectories dropped" in text
    assert main(["store", "info", "--store", str(tmp_path / "small"), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["discarded"] == 2 and got["discarded_pairs"] == 0 and got["bytes"]["vector"] > 0
    assert main(["store", "compact", "--store", str(tmp_path / "store"), "--out", str(tmp_path / "small")]) == 2
    assert "not an empty folder" in capsys.readouterr().err
    assert main(["store", "info", "--store", str(tmp_path / "nope")]) == 2
    assert "no such pair store" in capsys.readouterr().err


def test_served_over_grpc_the_copy_answers_as_the_original(artefacts, tmp_path):  # noqa: F811
    import grpc

    from server_fixtures import InProcess

    trajs = artefacts.trajectories
    _record(artefacts.index, tmp_path / "store", trajs)
    compact(tmp_path / "store", tmp_path / "small")
    seen, pairs = [], []
    for store in ("store", "small"):
        s = InProcess(artefacts.index, tmp_path / store)
        try:
            rows = [(e.trajectory_id, e.score, e.rank, e.n_pairs, e.finished, e.in_budget) for e in s.client.ranking()]
            info = s.client.info()
            with pytest.raises(grpc.RpcError) as e:
                s.client.get_trajectory(trajs[4].trajectory_id)
            seen.append((rows, info.n_trajectories, info.n_discarded_trajectories, e.value.code(), e.value.details()))
            pairs.append((info.n_stored_pairs, info.n_discarded_pairs))
        finally:
            s.close()
    assert seen[0] == seen[1] and seen[0][3] == grpc.StatusCode.NOT_FOUND and "was discarded" in seen[0][4]
    gone = len(trajs[4]) + len(trajs[5])
    assert pairs[0][0] - pairs[1][0] == gone and (pairs[0][1], pairs[1][1]) == (gone, 0) and seen[0][2] == 2


def test_serve_says_at_its_start_when_discarded_takes_hold_much_of_the_store(artefacts, tmp_path, capsys):  # noqa: F811
    from qoq.cli.serving import say_discarded

    _record(artefacts.index, tmp_path / "store", artefacts.trajectories)
    for store, says in (("store", True), ("small", False)):
        if store == "small":
            compact(tmp_path / "store", tmp_path / "small")
        sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / store))
        try:
            say_discarded(sc, store, min_bytes=0)
            say_discarded(sc, store)  # (35 KB of vectors: not worth a word)
        finally:
            sc.close()
        err = capsys.readouterr().err
        assert err.count("qoq store compact") == says, err
        if says:
            assert "35 of the store's 94 stored pairs (37%" in err


def test_the_operators_round_trip_with_real_processes(artefacts, tmp_path):  # noqa: F811
    """qoq serve, stream, discard, stop; qoq store info and compact (refused while the server runs); qoq serve on
    the copy: qoq top lists what it listed on the original."""
    import signal
    import subprocess
    import sys

    from server_fixtures import start_subprocess

    def cli(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
        r = subprocess.run([sys.executable, "-m", "qoq.cli", *args], capture_output=True, text=True, timeout=120)
        assert (r.returncode == 0) == ok, r.stderr[-2000:]
        return r

    def top(addr: str) -> list[str]:
        rows = cli("top", "--server", addr, "-n", "0").stdout.splitlines()
        return [" ".join(x for x in r.split() if "s" not in x or not x[0].isdigit()) for r in rows]  # (idle aside)

    p, addr = start_subprocess(artefacts.index, tmp_path / "store", "--insecure", "--featurizer-process", "off")
    try:
        cli("stream", "--server", addr, "--archive", str(artefacts.archive), "--hz", "0")
        cli("discard", "--server", addr, "demo_1", "demo_2")
        before = top(addr)
        r = cli("store", "compact", "--store", str(tmp_path / "store"), "--out", str(tmp_path / "small"), ok=False)
        assert "open in another process" in r.stderr and not (tmp_path / "small").exists()
        assert "held by pid" in cli("store", "info", "--store", str(tmp_path / "store")).stdout
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(60)
    cli("store", "compact", "--store", str(tmp_path / "store"), "--out", str(tmp_path / "small"))
    info = json.loads(cli("store", "info", "--store", str(tmp_path / "small"), "--json").stdout)
    assert info["discarded"] == 2 and info["discarded_pairs"] == 0 and info["served_by"] is None
    p, addr = start_subprocess(artefacts.index, tmp_path / "small", "--insecure", "--featurizer-process", "off")
    try:
        assert top(addr) == before and "demo_1" not in " ".join(before) and len(before) > 5, before
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(60)
