"""Failures of the disk under a running server (full, read-only, the store folder removed): nothing is
acknowledged that a restart does not find, and nothing is scored against state the store does not hold.
Found by a review (a full tmpfs, a read-only bind mount, ``rm -rf STORE``); reproduced here by making the
store's writes fail."""
from __future__ import annotations

import errno
import os
import shutil
import time

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.server.core import LiveScorer
from qoq.server.exceptions import StoreGone, Unavailable
from server_fixtures import artefacts, server  # noqa: F401


def _record(sc: LiveScorer, t, tid: str | None = None) -> None:
    tid = tid or t.trajectory_id
    [f.result(30) for f in sc.submit([(tid, i, t.obs[i], t.action[i]) for i in range(len(t))])]


def _full_disk(*_a, **_k):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("call", ["finish", "discard"])
def test_a_finish_or_discard_retried_after_a_failed_commit_is_stored(call, artefacts, tmp_path, monkeypatch):
    """The id stayed in memory after its commit failed, so the retry skipped the commit and answered OK
    for a finish / discard that no restart found (5 of 5, and 3 of 3, on a full tmpfs)."""
    import qoq.server.store as store_mod

    a, b = artefacts.trajectories[:2]
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        _record(sc, a)
        _record(sc, b)
        real = store_mod.write_json_atomic
        monkeypatch.setattr(store_mod, "write_json_atomic", _full_disk)
        with pytest.raises(OSError, match="No space left"):
            getattr(sc, call)(a.trajectory_id)
        monkeypatch.setattr(store_mod, "write_json_atomic", real)
        getattr(sc, call)(a.trajectory_id)  # the retry, once there is room
    finally:
        sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        st = sc.store.state
        assert a.trajectory_id in (st.finished if call == "finish" else st.discarded)
        ranked = {r.trajectory_id for r in sc.ranking()[0]}
        assert ranked == ({a.trajectory_id, b.trajectory_id} if call == "finish" else {b.trajectory_id})
    finally:
        sc.close()


@pytest.mark.parametrize("change", ["add", "remove"])
def test_a_validation_change_that_fails_to_persist_takes_the_scorer_out_of_service(change, artefacts, tmp_path,
                                                                                   monkeypatch):
    """The set changed in memory, the snapshot failed (a full disk), and the server went on scoring against
    a set its store did not hold: after a restart the set was the old one and the pairs scored meanwhile
    kept maxes of the other (one by 0.18). Now it stops scoring; a restart serves what the store holds,
    and every stored pair's score is a from-scratch rescoring's."""
    from qoq.indexer.index import ValidationIndex

    a, b = artefacts.trajectories[:2]
    extra = artefacts.validation[2]
    store = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        _record(sc, a)
        if change == "remove":
            sc.add_validation("positive", extra)
        before = sc.info()["n_positive_trajectories"]
        monkeypatch.setattr(ValidationIndex, "save", _full_disk)
        with pytest.raises(Unavailable, match="failed after the set changed in memory.*No space left"):
            if change == "add":
                sc.add_validation("positive", extra)
            else:
                sc.remove_validation("positive", extra.trajectory_id)
        with pytest.raises(Unavailable, match="stopped scoring"):  # (it scored b against the unsaved set)
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
        with pytest.raises(Unavailable, match="stopped scoring"):  # (it ranked by scores a restart would not find)
            sc.ranking()
        with pytest.raises(Unavailable, match="stopped scoring"):
            sc.trajectory(a.trajectory_id)
    finally:
        monkeypatch.undo()
        sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert sc.info()["n_positive_trajectories"] == before  # what the store held
        _record(sc, b)
        eng = Engine.load(store / "index")  # the store's snapshot, scored from scratch
        for t in (a, b):
            _, pairs, *_ = sc.trajectory(t.trajectory_id)
            np.testing.assert_allclose([p[1] for p in pairs], eng.score([t])["max"], atol=2e-3)
    finally:
        sc.close()


def test_a_store_removed_while_serving_stops_the_scorer_instead_of_acknowledging(artefacts, tmp_path):
    """``rm -rf STORE`` while serving: the open log segment (an unlinked file) took every record, the server
    acknowledged 180 pairs no restart could find, and zarr refilled a new folder with chunks alone."""
    a, b = artefacts.trajectories[:2]
    store = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        _record(sc, a)
        with sc.store._fold_lock:  # (not during a fold's writes: rmtree raised, or zarr made the folder again)
            shutil.rmtree(store)
        with pytest.raises(Unavailable, match="folder or its lock file was removed or replaced"):
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
        with pytest.raises(Unavailable):
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
        time.sleep(1.2)  # (two fold intervals: nothing is written into a folder made again)
        assert not store.exists()
    finally:
        with pytest.raises(StoreGone):
            sc.close()
    # moved away and back while a fold was due: the fold thread stopped for good, so the store stays gone
    # (appends went on being acknowledged into a log nothing folded, its records held in memory)
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store1"))
    try:
        _record(sc, a)
        with sc.store._fold_lock:  # (as above: a fold writing meanwhile made store1/ again)
            (tmp_path / "store1").rename(tmp_path / "away")
        end = time.monotonic() + 30  # (until a fold has seen it gone: a starved fold thread took longer than 1.2 s)
        while sc.store._gone is None and time.monotonic() < end:
            time.sleep(0.05)
        (tmp_path / "away").rename(tmp_path / "store1")
        with pytest.raises(Unavailable, match="removed or replaced"):
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
    finally:
        with pytest.raises(StoreGone):
            sc.close()
    # the lock file alone removed: a second server could open the store; this one stops storing
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store2"))
    try:
        _record(sc, a)
        (tmp_path / "store2" / "lock").unlink()
        with pytest.raises(Unavailable, match="lock file was removed"):
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
    finally:
        with pytest.raises(StoreGone):
            sc.close()


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EFBIG])
def test_a_full_disk_is_resource_exhausted_which_stations_retry(err, server, artefacts, monkeypatch):
    """It reached stations as INTERNAL ("OSError: [Errno 28]"), which ResilientStation does not retry, so a
    station's demo failed although the pair was not stored and could be sent again once there was room."""
    import grpc

    import qoq.server.store as store_mod
    from qoq.client.resilient import RETRYABLE

    t = artefacts.trajectories[0]
    real, calls = store_mod.write_all, []

    def full_once(fd, data):
        calls.append(1)
        if len(calls) == 1:
            raise OSError(err, os.strerror(err))
        return real(fd, data)

    monkeypatch.setattr(store_mod, "write_all", full_once)
    with pytest.raises(grpc.RpcError) as e:
        server.client.score_pairs([(f"full-{err}", 0, t.obs[0], t.action[0])])
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and e.value.code() in RETRYABLE
    full = "a file of its store reached its size limit" if err == errno.EFBIG else "the server's disk is full"
    assert full in e.value.details() and "this error answers were not stored" in e.value.details()
    assert server.client.score_pairs([(f"full-{err}", 0, t.obs[0], t.action[0])])[0].n_pairs == 1  # (the retry)


def test_an_existing_store_says_it_serves_its_own_validation_set_not_the_given_index(artefacts, tmp_path, caplog):
    """``qoq serve --index OTHER --store OLD`` served OLD's snapshot and said nothing of OTHER."""
    import logging

    store = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    _record(sc, artefacts.trajectories[0])
    sc.add_validation("positive", artefacts.validation[2])
    sc.close()
    with caplog.at_level(logging.WARNING, logger="qoq.server.recovery"):
        LiveScorer(Engine.load(store / "index"), str(store)).close()  # (its own set: nothing to say)
        assert not caplog.records
        LiveScorer(Engine.load(artefacts.index), str(store)).close()
    assert "serves its own validation snapshot (3+/0- validation trajectories), not the --index given " \
           "(2+/0- validation trajectories)" in caplog.text


def test_a_store_says_so_of_an_index_with_its_ids_but_other_vectors_or_another_search(artefacts, tmp_path, caplog):
    """Only the sets' trajectory ids were compared: validation demos recorded again under their names, or the
    index rebuilt with --index-type hnsw, and the store served its old set / flat search without a word."""
    import logging

    from qoq.indexer.index import IndexConfig
    from qoq.indexer.trajectory import Trajectory

    store = tmp_path / "store"
    LiveScorer(Engine.load(artefacts.index), str(store)).close()
    again = Engine.load(artefacts.index)
    t = artefacts.validation[0]
    again.index.remove(t.trajectory_id)
    again.add_validation([Trajectory(t.trajectory_id, t.obs[::-1].copy(), t.action[::-1].copy())])
    again.save(tmp_path / "again")
    hnsw = Engine.load(artefacts.index)
    hnsw.index.set_index_config(IndexConfig(kind="hnsw"))
    hnsw.save(tmp_path / "hnsw")
    flat = Engine.load(artefacts.index)
    flat.index.set_index_config(IndexConfig(kind="flat", nlist=7))  # (nlist unused by a flat search)
    flat.save(tmp_path / "flat")
    with caplog.at_level(logging.WARNING, logger="qoq.server.recovery"):
        LiveScorer(Engine.load(artefacts.index), str(store)).close()  # (the same set, added in the same way)
        LiveScorer(Engine.load(tmp_path / "flat"), str(store)).close()  # (the same search: was warned of)
        assert not caplog.records
        LiveScorer(Engine.load(tmp_path / "again"), str(store)).close()
        assert "(the same trajectory ids, other vectors: demos recorded again?)" in caplog.text
        caplog.clear()
        LiveScorer(Engine.load(tmp_path / "hnsw"), str(store)).close()
    assert "searches its validation set as it was built (flat, exact), not as the --index given (hnsw, M 32, " \
           "ef_search 128, ef_construction 80)" in caplog.text and "other vectors" not in caplog.text


def test_a_store_path_that_cannot_be_checked_is_said_once_not_every_interval(artefacts, tmp_path, monkeypatch, caplog):
    """EACCES / ELOOP on the store's path: the idle check logged a traceback every 0.5 s, as a fold failure."""
    import logging

    from qoq.server.store import PairStore

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        checks = [0]

        def denied(self):
            checks[0] += 1
            raise PermissionError(errno.EACCES, "Permission denied")
        with caplog.at_level(logging.ERROR, logger="qoq.server.store"):
            monkeypatch.setattr(PairStore, "_identity_now", denied)
            deadline = time.monotonic() + 30  # (four checks: 2 s when idle, longer on a starved machine)
            while checks[0] < 4 and time.monotonic() < deadline:
                time.sleep(0.1)
            monkeypatch.undo()
        assert checks[0] >= 4
        said = [r for r in caplog.records if "Permission denied" in r.getMessage()]
        assert len(said) == 1 and "checking that the store is there" in said[0].getMessage()
        assert not any(r.exc_info for r in caplog.records)
        _record(sc, artefacts.trajectories[0])  # (not gone: it goes on)
    finally:
        sc.close()
