"""A truncated or corrupted store / index file is detected at start, with an error naming the file;
the server refuses to start rather than serve wrong data."""
from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.indexer.errors import CorruptArtefact
from qoq.server.core import LiveScorer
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


CASES = {
    "vector_bit_flip": (lambda s: _flip(_chunk(s, "vector"), 100), "pairs.zarr/vector"),
    "obs_truncated": (lambda s: _truncate(_chunk(s, "obs")), "pairs.zarr/obs"),
    "ids_chunk_missing": (lambda s: _chunk(s, "ids").unlink(), "pairs.zarr/ids/c/0/0"),
    "maxes_bit_flip": (lambda s: _flip(_chunk(s, "maxes"), 20), "pairs.zarr/maxes"),
    "state_truncated": (lambda s: _truncate(s / "state.json"), "state.json"),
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
    return t, acked


def test_wal_is_replayed_after_a_crash(artefacts, tmp_path):
    import json

    store = tmp_path / "store"
    t, acked = _crashed_store(artefacts, store)
    assert json.loads((store / "state.json").read_text())["n_pairs"] == 0 and list(store.glob("wal.*.log"))
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert not list(store.glob("wal.*.log")) and json.loads((store / "state.json").read_text())["n_pairs"] == len(t)
        ts, pairs = sc.trajectory(t.trajectory_id)
        assert [p[0] for p in pairs] == list(range(len(t)))
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
        assert sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30).duplicate
    finally:
        sc.close()


def test_wal_torn_tail_is_dropped_and_bad_checksum_detected(artefacts, tmp_path):
    store = tmp_path / "store"
    t, acked = _crashed_store(artefacts, store)
    (seg,) = store.glob("wal.*.log")
    data = seg.read_bytes()
    torn, flipped = tmp_path / "torn", tmp_path / "flipped"
    shutil.copytree(store, torn)
    (torn / seg.name).write_bytes(data[:-10])  # a kill -9 in the middle of the last (unacknowledged) write
    sc = LiveScorer(Engine.load(artefacts.index), str(torn))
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


def test_a_failed_log_write_loses_nothing_acknowledged_and_mixes_no_trajectories(artefacts, tmp_path, monkeypatch):
    """Disk full during a micro-batch: its pairs fail (never acknowledged), the log is cut back, codes are not
    handed out, and the next trajectories store and restart cleanly."""
    import qoq.server.store as store_mod

    store = tmp_path / "store"
    a, b = artefacts.trajectories[0], artefacts.trajectories[1]
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    real = store_mod._write_all
    calls = {"n": 0}

    def flaky(fd, data):
        calls["n"] += 1
        if calls["n"] == 1:
            real(fd, data[: len(data) // 2])  # a torn, partial record
            raise OSError(28, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(store_mod, "_write_all", flaky)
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
            _, pairs = sc.trajectory(t.trajectory_id)
            assert [p[0] for p in pairs] == list(range(len(t)))
            np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in got], atol=1e-9)
    finally:
        sc.close()


def test_fsync_mode_flushes_every_acknowledged_batch(artefacts, tmp_path, monkeypatch):
    import os as _os

    import qoq.server.store as store_mod

    calls = []
    real = _os.fsync
    monkeypatch.setattr(store_mod.os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    t = artefacts.trajectories[0]
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"), fsync=True)
    try:
        before = len(calls)
        sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30)
        assert len(calls) > before  # the acknowledged batch was flushed to disk first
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
        _, pairs = sc.trajectory(t.trajectory_id)
        np.testing.assert_allclose([p[1] for p in pairs], [r.score for r in acked], atol=1e-9)
        assert (sc.store.read_rows("action", range(len(t))) == 0).all()
    finally:
        sc.close()
