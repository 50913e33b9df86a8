"""A truncated or corrupted store / index file is detected at start, with an error naming the file;
the server refuses to start rather than serve wrong data."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import struct
import sys
import zlib

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.indexer.errors import CorruptArtefact, InvalidInput
from qoq.server.core import LiveScorer
from qoq.server.store import PairStore
from server_fixtures import artefacts  # noqa: F401


@pytest.fixture(scope="module")
def good_store(artefacts, tmp_path_factory):
    store = tmp_path_factory.mktemp("rel_store") / "store"
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    for t in artefacts.trajectories[:3]:
        [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])]
    sc.finish(artefacts.trajectories[0].trajectory_id)
    sc.close()
    return store


def _flip(p, at=-8):
    b = bytearray(p.read_bytes())
    b[at] ^= 0x40
    p.write_bytes(bytes(b))


def _truncate(p, keep=0.5):
    b = p.read_bytes()
    p.write_bytes(b[: int(len(b) * keep)])


def _chunk(store, name):
    return store / "pairs.zarr" / name / "c" / "0" / "0"


def _faiss(store):
    return sorted((store / "index").glob("*.faiss"))[0]


def _edit_state(store, **fields):
    """An edit of state.json that leaves valid JSON (was served without a word)."""
    state = json.loads((store / "state.json").read_text())
    (store / "state.json").write_text(json.dumps({**state, **{k: f(state[k]) for k, f in fields.items()}}))


CASES = {
    "vector_bit_flip": (lambda s: _flip(_chunk(s, "vector"), 100), "pairs.zarr/vector"),
    "obs_truncated": (lambda s: _truncate(_chunk(s, "obs")), "pairs.zarr/obs"),
    "ids_chunk_missing": (lambda s: _chunk(s, "ids").unlink(), "pairs.zarr/ids/c/0/0"),
    "action_chunk_missing": (lambda s: _chunk(s, "action").unlink(), "pairs.zarr/action/c/0/0"),
    "maxes_bit_flip": (lambda s: _flip(_chunk(s, "maxes"), 20), "pairs.zarr/maxes"),
    "state_truncated": (lambda s: _truncate(s / "state.json"), "state.json"),
    "state_pair_count_edited": (lambda s: _edit_state(s, n_pairs=lambda n: n - 1), "state.json"),
    "state_ids_swapped": (lambda s: _edit_state(s, trajectories=lambda t: t[::-1]), "state.json"),
    "array_meta_corrupt": (lambda s: (s / "pairs.zarr" / "action" / "zarr.json").write_text("{not json"), "action"),
    "index_faiss_truncated": (lambda s: _truncate(_faiss(s)), ".faiss"),
    "index_manifest_corrupt": (lambda s: _truncate(s / "index" / "index.json"), "index.json"),
    "index_vector_bit_flip": (lambda s: _flip(_faiss(s), -16), ".faiss"),
    "index_snapshot_missing": (lambda s: shutil.rmtree(s / "index"), "index"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_corruption_is_detected_naming_the_file(case, artefacts, good_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(good_store, store)
    LiveScorer(Engine.load(artefacts.index), str(store)).close()  # the copy itself is fine
    damage, name = CASES[case]
    damage(store)
    with pytest.raises(CorruptArtefact) as e:
        LiveScorer(Engine.load(artefacts.index), str(store)).close()
    assert name in str(e.value) and str(store) in str(e.value), str(e.value)


def test_qoq_serve_refuses_a_corrupt_store(artefacts, good_store, tmp_path):
    store = tmp_path / "store"
    shutil.copytree(good_store, store)
    _flip(_chunk(store, "vector"), 100)
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "serve", "--index", str(artefacts.index), "--store", str(store),
                        "--port", "0", "--insecure"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "listening" not in r.stdout
    assert "pairs.zarr/vector" in r.stderr and "corrupt" in r.stderr


def test_a_damaged_chunk_met_folding_the_log_is_corruption_at_start_up_and_while_serving(artefacts, good_store,
                                                                                        tmp_path, caplog):
    """Folding the log reads the partly filled last chunk back to rewrite it: a damaged one raised zarr's
    ValueError -- a traceback from qoq serve after a crash (it names the array after a clean stop), INTERNAL to
    FinishTrajectory, and a logged traceback every 0.5 s from the background folder (found by a review)."""
    t = artefacts.trajectories[3]
    crashed = tmp_path / "crashed"
    shutil.copytree(good_store, crashed)
    sc = LiveScorer(Engine.load(artefacts.index), str(crashed))
    sc.store._closed.set()  # no fold: the new pairs stay in the log, as a kill -9 leaves them
    sc.store._folder.join()
    [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(5)])]
    os.close(sc.store._lock_fd)
    sc.store._lock_fd = None
    assert list(crashed.glob("wal.*.log"))
    _flip(_chunk(crashed, "vector"), 100)
    with pytest.raises(CorruptArtefact, match="pairs.zarr/vector: corrupt chunk data"):
        LiveScorer(Engine.load(artefacts.index), str(crashed)).close()

    live = tmp_path / "live"
    shutil.copytree(good_store, live)
    sc = LiveScorer(Engine.load(artefacts.index), str(live))
    try:
        _flip(_chunk(live, "vector"), 100)
        assert len([f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(5)])]) == 5
        with pytest.raises(CorruptArtefact, match="pairs.zarr/vector: corrupt chunk data"):  # (DATA_LOSS)
            sc.finish(t.trajectory_id)
        import time

        time.sleep(1.6)  # three background folds
        said = [r for r in caplog.records if "folding the write-ahead log failed" in r.getMessage()]
        assert len(said) <= 1 and not any(r.exc_info for r in said), [r.getMessage() for r in said]
    finally:
        with pytest.raises(CorruptArtefact):
            sc.close()  # (the rows stay in the log: nothing acknowledged goes)
    assert list(live.glob("wal.*.log"))


# ---- the write-ahead log (server/store.py) ---------------------------------------------------------
def _crashed_store(artefacts, store, batches=3):
    """A scorer whose acknowledged pairs are only in the write-ahead log (no fold), then abandoned
    as a kill -9 would leave it; returns the acknowledged results."""
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    sc.store._closed.set()  # stop the background folder: nothing reaches zarr
    sc.store._folder.join()
    t = artefacts.trajectories[1]
    acked, per = [], len(t) // batches
    for k in range(batches):
        lo, hi = k * per, (k + 1) * per if k < batches - 1 else len(t)
        acked += [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(lo, hi)])]
    os.close(sc.store._lock_fd)  # as the process's death would release the store's lock
    sc.store._lock_fd = None
    return t, acked


def test_wal_is_replayed_after_a_crash(artefacts, tmp_path):

    store = tmp_path / "store"
    t, acked = _crashed_store(artefacts, store)
    assert json.loads((store / "state.json").read_text())["n_pairs"] == 0 and list(store.glob("wal.*.log"))
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert not list(store.glob("wal.*.log")) and json.loads((store / "state.json").read_text())["n_pairs"] == len(t)
        ts, pairs, *_ = sc.trajectory(t.trajectory_id)
        assert [p[0] for p in pairs] == list(range(len(t)))
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
        assert sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30).duplicate
    finally:
        sc.close()


def test_wal_torn_tail_is_dropped_and_bad_checksum_detected(artefacts, tmp_path, caplog):
    store = tmp_path / "store"
    t, acked = _crashed_store(artefacts, store)
    (seg,) = store.glob("wal.*.log")
    data = seg.read_bytes()
    torn, flipped = tmp_path / "torn", tmp_path / "flipped"
    shutil.copytree(store, torn)
    (torn / seg.name).write_bytes(data[:-10])  # a kill -9 in the middle of the last (unacknowledged) write
    zeros = tmp_path / "zeros"  # (and the zeros a power cut can leave past a file's last write, shorter than a header)
    shutil.copytree(store, zeros)
    (zeros / seg.name).write_bytes(data + bytes(20))
    LiveScorer(Engine.load(artefacts.index), str(zeros)).close()
    assert caplog.text.count("dropped a torn last record") == 1
    sc = LiveScorer(Engine.load(artefacts.index), str(torn))
    assert f"{seg.name}: dropped a torn last record" in caplog.text and caplog.text.count("dropped a torn") == 2
    try:
        n = sc.info()["n_stored_pairs"]
        assert 0 < n < len(t) and n == 2 * (len(t) // 3)
        # the stream continues from the last complete record
        assert not sc.submit([(t.trajectory_id, n, t.obs[n], t.action[n])])[0].result(30).duplicate
    finally:
        sc.close()
    shutil.copytree(store, flipped)
    _flip(flipped / seg.name, 200)
    with pytest.raises(CorruptArtefact) as e:
        LiveScorer(Engine.load(artefacts.index), str(flipped)).close()
    assert seg.name in str(e.value) and "checksum" in str(e.value)


def _records(data):
    """``(offset, header fields)`` of each record of a log segment written by this QoQ."""
    from qoq.server.wal import _HDR

    pos, out = 0, []
    while pos < len(data):
        f = _HDR.unpack_from(data, pos)
        out.append((pos, f))
        pos += _HDR.size + f[3]
    return out


def test_a_flipped_bit_in_the_last_records_size_is_corruption_not_a_torn_write(artefacts, tmp_path, caplog):
    """The size field said the record ran past the file's end, so an acknowledged batch was dropped as a
    "torn last record" (the crash hunt): the header has its own checksum now."""
    from qoq.server.wal import _HDR

    store = tmp_path / "store"
    _crashed_store(artefacts, store)
    (seg,) = store.glob("wal.*.log")
    data = bytearray(seg.read_bytes())
    last, _ = _records(bytes(data))[-1]
    data[last + 12 + 2] ^= 0x01  # the size field's third byte: 64 KiB more than the file holds
    assert last + _HDR.size + struct.unpack_from("<I", data, last + 12)[0] > len(data)
    seg.write_bytes(bytes(data))
    with pytest.raises(CorruptArtefact, match="header checksum") as e:
        LiveScorer(Engine.load(artefacts.index), str(store)).close()
    assert seg.name in str(e.value) and "torn" not in caplog.text


def test_a_log_of_the_first_record_format_is_replayed(artefacts, tmp_path):
    """A crash of an older QoQ left records of the first format (magic QWAL, one crc over header and payload):
    they are replayed, every acknowledged pair with its score."""
    from qoq.server.wal import _HDR, _HDR_V1

    store = tmp_path / "store"
    t, acked = _crashed_store(artefacts, store)
    (seg,) = store.glob("wal.*.log")
    data, old = seg.read_bytes(), []
    for pos, (_, _, _, size, *fields) in _records(data):
        payload = data[pos + _HDR.size:pos + _HDR.size + size]
        tail = _HDR_V1.pack(b"QWAL", 0, size, *fields)[8:]
        old.append(b"QWAL" + struct.pack("<I", zlib.crc32(payload, zlib.crc32(tail))) + tail + payload)
    seg.write_bytes(b"".join(old))
    flipped = tmp_path / "flipped"  # (that format has no header checksum: a size that does not fit its rows is
    shutil.copytree(store, flipped)  #  damage, not a torn write -- it dropped an acknowledged batch)
    data = bytearray((flipped / seg.name).read_bytes())
    last = len(b"".join(old[:-1]))
    data[last + 8 + 2] ^= 0x01  # (the size field's third byte: 64 KiB more than the file holds)
    (flipped / seg.name).write_bytes(bytes(data))
    with pytest.raises(CorruptArtefact, match="damaged header"):
        LiveScorer(Engine.load(artefacts.index), str(flipped)).close()
    torn = tmp_path / "torn"  # (and a cut one is still a torn write)
    shutil.copytree(store, torn)
    (torn / seg.name).write_bytes(b"".join(old)[:-10])
    LiveScorer(Engine.load(artefacts.index), str(torn)).close()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert sc.info()["n_stored_pairs"] == len(t)
        _, pairs, *_ = sc.trajectory(t.trajectory_id)
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
    finally:
        sc.close()


class _Killed(BaseException):
    """Stands for a kill -9: no ``except Exception`` (zarr's clean-up of its temp file) runs."""


def test_a_fold_killed_in_a_chunk_write_leaves_no_temp_files_after_a_restart(artefacts, tmp_path, monkeypatch):
    """zarr writes each chunk to ``<key>.<uuid>.partial`` and renames it: a kill between the two left the temp
    file in the store for good (the crash hunt). The restart sweeps them, and every acknowledged pair is there."""
    import pathlib

    store = tmp_path / "store"
    t, acked = _crashed_store(artefacts, store)
    real = pathlib.Path.replace

    def killed_before_the_rename(self, target):
        if self.name.endswith(".partial") and "c" in self.parts:  # a chunk (pairs.zarr/<column>/c/...)
            raise _Killed
        return real(self, target)

    eng = Engine.load(artefacts.index)
    monkeypatch.setattr(pathlib.Path, "replace", killed_before_the_rename)
    with pytest.raises(_Killed):  # the restart folds the log into zarr: its first chunk write is "killed"
        PairStore(store, eng.config_hash, eng.featurizer.dim, fold_interval=None)
    monkeypatch.undo()
    assert list(store.rglob("*.partial"))
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert not list(store.rglob("*.partial"))
        _, pairs, *_ = sc.trajectory(t.trajectory_id)
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
    finally:
        sc.close()


def test_a_log_segment_whose_close_fails_takes_no_more_records_and_its_rows_are_folded(artefacts, tmp_path,
                                                                                     monkeypatch, caplog):
    """On NFS / FUSE close() can fail (a failed write-back) after freeing the descriptor: the store kept the
    number, and the next acknowledged record went into whichever file was opened next (the write-failure
    hunt: 12 pairs acknowledged, 8 found after a restart)."""
    import errno
    import logging

    store = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    sc.store._closed.set()  # (no background fold: this test folds)
    sc.store._folder.join()
    a, b = artefacts.trajectories[:2]
    _record_all = lambda t, lo, hi: [f.result(30) for f in sc.submit(  # noqa: E731
        [(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(lo, hi)])]
    _record_all(a, 0, len(a))
    wal_fd, real = sc.store._wal_fd, os.close

    def close_then_fail(fd):
        real(fd)
        if fd == wal_fd:
            raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(os, "close", close_then_fail)
    with caplog.at_level(logging.ERROR, logger="qoq.server.store"):
        sc.store.flush()
    monkeypatch.undo()
    assert "closing a write-ahead log segment failed" in caplog.text
    other = tmp_path / "other.bin"
    fd = os.open(other, os.O_RDWR | os.O_CREAT)
    try:
        assert fd == wal_fd  # (the lowest free number: the one the failed close freed)
        _record_all(b, 0, len(b))
        assert os.fstat(fd).st_size == 0  # nothing of the store's went into it
    finally:
        real(fd)
    sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert sc.info()["n_stored_pairs"] == len(a) + len(b)
    finally:
        sc.close()


def test_a_failed_log_write_loses_nothing_acknowledged_and_mixes_no_trajectories(artefacts, tmp_path, monkeypatch):
    """Disk full during a micro-batch: its pairs fail (never acknowledged), the log is cut back, codes are not
    handed out, and the next trajectories store and restart cleanly."""
    import qoq.server.store as store_mod

    store = tmp_path / "store"
    a, b = artefacts.trajectories[0], artefacts.trajectories[1]
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    real = store_mod.write_all
    calls = {"n": 0}

    def flaky(fd, data):
        calls["n"] += 1
        if calls["n"] == 1:
            real(fd, data[: len(data) // 2])  # a torn, partial record
            raise OSError(28, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(store_mod, "write_all", flaky)
    try:
        with pytest.raises(Exception):
            sc.submit([(a.trajectory_id, 0, a.obs[0], a.action[0])])[0].result(30)
        got_b = [f.result(30) for f in sc.submit([(b.trajectory_id, i, b.obs[i], b.action[i]) for i in range(len(b))])]
        got_a = [f.result(30) for f in sc.submit([(a.trajectory_id, i, a.obs[i], a.action[i]) for i in range(len(a))])]
    finally:
        sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))  # reopen: replay must find a clean log
    try:
        for t, got in ((a, got_a), (b, got_b)):
            _, pairs, *_ = sc.trajectory(t.trajectory_id)
            assert [p[0] for p in pairs] == list(range(len(t)))
            np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in got], atol=1e-9)
    finally:
        sc.close()


def test_a_failed_log_write_that_cannot_be_cut_back_stops_the_scorer(artefacts, tmp_path, monkeypatch):
    """The cut back (ftruncate) of a torn record failed too: the next record went after the torn one, and the
    log no longer replayed (a damaged record before the last). Now nothing more is written to it."""
    import errno

    import qoq.server.store as store_mod
    from qoq.server.exceptions import Unavailable

    store = tmp_path / "store"
    a, b = artefacts.trajectories[0], artefacts.trajectories[1]
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        acked = [f.result(30) for f in sc.submit([(a.trajectory_id, i, a.obs[i], a.action[i]) for i in range(3)])]
        real = store_mod.write_all

        def torn(fd, data):
            real(fd, data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

        def no_truncate(*_a):
            raise OSError(errno.EIO, "Input/output error")

        monkeypatch.setattr(store_mod, "write_all", torn)
        monkeypatch.setattr(os, "ftruncate", no_truncate)
        with pytest.raises(Exception):  # (the disk full, or already the stop below: not acknowledged)
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
        monkeypatch.undo()
        with pytest.raises(Unavailable, match="could not be cut back"):
            sc.submit([(b.trajectory_id, 0, b.obs[0], b.action[0])])[0].result(30)
    finally:
        sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))  # the torn record is the log's last: dropped
    try:
        _, pairs, *_ = sc.trajectory(a.trajectory_id)
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
        assert sc.info()["n_trajectories"] == 1
    finally:
        sc.close()


def test_fsync_mode_flushes_every_acknowledged_batch(artefacts, tmp_path, monkeypatch):
    import os as _os

    import qoq.server.store as store_mod

    calls, syncs, dirs = [], [], []
    real, real_sync, real_dir = _os.fsync, _os.sync, store_mod.fsync_dir
    monkeypatch.setattr(store_mod.os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    monkeypatch.setattr(store_mod.os, "sync", lambda: (syncs.append(1), real_sync())[1])
    monkeypatch.setattr(store_mod, "fsync_dir", lambda p: (dirs.append(p), real_dir(p))[1])
    t = artefacts.trajectories[0]
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"), fsync=True)
    try:
        before = len(calls)
        sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30)
        assert len(calls) > before  # the acknowledged batch was flushed to disk first
        assert dirs == [tmp_path / "store"]  # and its new log segment's name with it
        sc.store.flush()
        n = len(syncs)
        sc.finish(t.trajectory_id)  # metadata alone (nothing to fold): state.json reaches the disk too
        assert len(syncs) > n
    finally:
        sc.close()


def test_a_station_holding_still_zero_actions_reopens(artefacts, tmp_path):
    """A chunk that is all fill value (zero actions while the operator holds still) is still written:
    the open check requires every chunk under the commit mark, so skipping it (zarr's default) made
    the store refuse to open as 'corrupt' after a restart."""
    store = tmp_path / "store"
    t = artefacts.trajectories[0]
    zero = np.zeros_like(t.action[0])
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        acked = [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], zero) for i in range(len(t))])]
        sc.finish(t.trajectory_id)  # folds the log into zarr
    finally:
        sc.close()
    assert (store / "pairs.zarr" / "action" / "c" / "0" / "0").is_file()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        _, pairs, *_ = sc.trajectory(t.trajectory_id)
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
        assert (sc.store.read_rows("action", range(len(t))) == 0).all()
    finally:
        sc.close()


def test_a_store_written_before_every_chunk_was_written_opens_with_its_zero_chunks(artefacts, good_store, tmp_path):
    """Stores of format /1 and /2 may lack an obs / action chunk that was all zeros (zarr skipped it):
    those open, reading zeros; a missing chunk of any other column is still corruption."""

    store = tmp_path / "store"
    shutil.copytree(good_store, store)
    state = json.loads((store / "state.json").read_text())
    assert state["format"] == "qoq.pair_store/3"
    del state["sha256"]  # (written from /3 on)
    (store / "state.json").write_text(json.dumps({**state, "format": "qoq.pair_store/2"}))
    _chunk(store, "action").unlink()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert (sc.store.read_rows("action", range(sc.store.state.n_pairs)) == 0).all()
    finally:
        sc.close()
    # the skipped chunk was written and the store moved to /3: from now on a lost chunk is corruption
    assert json.loads((store / "state.json").read_text())["format"] == "qoq.pair_store/3"
    assert _chunk(store, "action").is_file()
    _chunk(store, "maxes").unlink()
    with pytest.raises(CorruptArtefact, match="pairs.zarr/maxes/c/0/0"):
        LiveScorer(Engine.load(artefacts.index), str(store)).close()


def test_a_crash_between_the_index_snapshots_renames_recovers(artefacts, good_store, tmp_path):
    """kill -9 inside ValidationIndex.save: after its first rename the snapshot is missing and the
    previous one is whole in .index.old (the store refused to open); a crash before it leaves a temp dir."""
    store = tmp_path / "store"
    shutil.copytree(good_store, store)
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    before = sc.ranking()[0]
    sc.close()
    (store / "index").rename(store / ".index.old")
    (store / ".index.x1y2z3").mkdir()
    (store / ".index.x1y2z3" / "positive.faiss").write_bytes(b"half a snapshot")
    (store / ".index.x1y2z3.lock").write_bytes(b"")  # (the killed writer's lock: indexer/swap.temp_dir)
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert [(r.trajectory_id, r.score) for r in sc.ranking()[0]] == [(r.trajectory_id, r.score) for r in before]
    finally:
        sc.close()
    assert (store / "index").is_dir() and not list(store.glob(".index.*"))


@pytest.mark.parametrize("vectors", ["memory", "disk"])
def test_a_crash_between_the_index_snapshot_and_the_maxes_rewrite_rescores_on_reopen(artefacts, tmp_path, vectors):
    """kill -9 inside AddValidation after the index snapshot, before the stored maxes are rewritten:
    the reopened store must notice (the snapshot's store_version) and rescore, not trust the old maxes
    (a mutant that dropped the version check passed every test; found by a test review). With the vectors
    left on disk each block is rescored as it is read."""
    store = str(tmp_path / "store")
    sc = LiveScorer(Engine.load(artefacts.index), store, vectors=vectors)
    trajs = artefacts.trajectories
    for t in trajs:
        [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])]

    def killed(*a, **k):
        raise KeyboardInterrupt("kill -9 here")
    sc.store.rewrite_maxes = killed
    with pytest.raises(KeyboardInterrupt):
        sc.add_validation("positive", artefacts.validation[2])
    sc.store._closed.set()
    sc.store._folder.join()
    os.close(sc.store._lock_fd)  # as the process's death would release the store's lock
    sc.store._lock_fd = None
    again = LiveScorer(Engine.load(artefacts.index), store, vectors=vectors)
    try:
        ref = Engine.load(artefacts.index)
        ref.add_validation([artefacts.validation[2]])
        want = {r.trajectory_id: r.score for r in ref.rank(trajs, budget=len(trajs) // 2)[0]}
        got = {r.trajectory_id: r.score for r in again.ranking()[0]}
        assert got.keys() == want.keys()
        np.testing.assert_allclose([got[t] for t in want], list(want.values()), rtol=0, atol=1e-6)
    finally:
        again.close()


def test_one_server_per_store(artefacts, tmp_path):
    """A second scorer or `qoq serve` on a store in use is refused before it reads anything (it would
    replay and delete the first one's live log segment); the lock goes with its holder, kill -9 included."""
    from qoq.server.exceptions import StoreInUse

    store = tmp_path / "store"
    t = artefacts.trajectories[0]
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        sc.store._closed.set()  # no folds: the acknowledged pairs stay in the live log segment
        sc.store._folder.join()
        acked = [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(4)])]
        with pytest.raises(StoreInUse, match=f"open in another process \\(pid {os.getpid()}\\)"):
            LiveScorer(Engine.load(artefacts.index), str(store))
        r = subprocess.run([sys.executable, "-m", "qoq.cli", "serve", "--index", str(artefacts.index), "--store",
                            str(store), "--port", "0", "--insecure"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and "listening" not in r.stdout and "open in another process" in r.stderr, r.stderr
        assert list(store.glob("wal.*.log"))  # still there for the first scorer
        acked += [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(4, 6)])]
    finally:
        sc.close()
    import qoq.server.app as app

    loads = []
    load = app.Engine.load
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    app.Engine.load = lambda *a, **kw: loads.append(a) or load(*a, **kw)
    try:  # refused before the index loads (seconds of it came first: a user walkthrough), a foreign folder too
        with pytest.raises(StoreInUse):
            app.open_scorer(artefacts.index, store, app.ServerConfig(insecure=True))
        (tmp_path / "mine").mkdir()
        (tmp_path / "mine" / "notes.txt").write_text("x")
        with pytest.raises(InvalidInput, match="exists and is not a QoQ pair store"):
            app.open_scorer(artefacts.index, tmp_path / "mine", app.ServerConfig(insecure=True))
        assert loads == []
    finally:
        app.Engine.load = load
        sc.close()
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from qoq.server.store import PairStore; "
                               f"PairStore({str(store)!r}, {sc.engine.config_hash!r}, {sc.engine.featurizer.dim}); "
                               "print('open', flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(StoreInUse):
            LiveScorer(Engine.load(artefacts.index), str(store))
    finally:
        holder.kill()
        holder.wait()
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        _, pairs, *_ = sc.trajectory(t.trajectory_id)
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
    finally:
        sc.close()
