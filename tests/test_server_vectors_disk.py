"""``qoq serve --vectors disk``: no stored vector in memory; a validation change reads them back from the store
block by block and gives what the in-memory server and a rescoring from scratch give."""
from __future__ import annotations

import errno
import signal

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.server.core import LiveScorer
from server_fixtures import InProcess, artefacts, start_subprocess, synth  # noqa: F401
import test_server_scoring as scoring


@pytest.fixture
def small_blocks(monkeypatch):
    """8 vectors a chunk and 3 chunks a read block: the 135 stored rows span many blocks, the last one short."""
    import qoq.server.columns as columns_mod

    monkeypatch.setattr(columns_mod, "CHUNK_BYTES", 8 << 10)
    monkeypatch.setattr(columns_mod, "BLOCK_BYTES", 3 * (8 << 10))


def _stream(sc: LiveScorer, trajs) -> None:
    for t in trajs:
        for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))]):
            f.result(30)


def test_validation_changes_read_from_disk_rescore_exactly(artefacts, tmp_path, small_blocks):  # noqa: F811
    s = InProcess(artefacts.index, tmp_path / "store", vectors="disk")
    try:
        assert s.scorer.pairs._vec is None and s.client.info().stored_vectors == "disk"
        scoring.test_validation_add_remove_rescores_exactly(s, artefacts)  # (add, negatives, remove, from a stored one)
    finally:
        s.close()


def test_disk_and_memory_give_the_same_stored_maxes_at_every_change(artefacts, tmp_path, small_blocks):  # noqa: F811
    trajs, val, neg = artefacts.trajectories, artefacts.validation, artefacts.negative
    mem, disk = (LiveScorer(Engine.load(artefacts.index), str(tmp_path / v), vectors=v) for v in ("memory", "disk"))
    try:
        reads = []
        real = disk.store.vector_blocks
        disk.store.vector_blocks = lambda *a: reads.append(1) or real(*a)
        changes = [lambda sc: sc.add_validation("positive", val[2]),
                   lambda sc: sc.add_validation("negative", neg[0]),
                   lambda sc: sc.add_validation("negative", neg[1]),
                   lambda sc: sc.remove_validation("positive", "val_0"),
                   lambda sc: sc.remove_validation("negative", neg[0].trajectory_id),
                   lambda sc: sc.add_validation("positive", stored_id=trajs[3].trajectory_id, validation_id="s3")]
        for sc in (mem, disk):
            _stream(sc, trajs[:5])
        for i, change in enumerate(changes):
            for sc in (mem, disk):
                change(sc)
                _stream(sc, [trajs[5 + i]] if 5 + i < len(trajs) else [])  # (pairs after a change, too)
            assert disk.pairs.n == mem.pairs.n
            for got, want in zip(disk.pairs.maxes(), mem.pairs.maxes()):
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
            np.testing.assert_array_equal(disk.pairs.vectors, mem.pairs.vectors)
            assert [r.trajectory_id for r in disk.ranking()[0]] == [r.trajectory_id for r in mem.ranking()[0]]
        assert len(reads) >= len(changes) - 1  # (a flat index's add and every removal read the stored vectors)
    finally:
        mem.close()
        disk.close()


def test_add_validation_on_an_approximate_index_reads_the_vectors_back(artefacts, tmp_path, small_blocks):  # noqa: F811
    from qoq.indexer.index import IndexConfig
    from qoq.indexer.scoring import pair_scores

    eng = Engine.load(artefacts.index)
    eng.add_validation(synth(10, True, seed=5, prefix="more"), "positive")
    eng.index.set_index_config(IndexConfig("ivf", nlist=4, nprobe=1))
    eng.save(tmp_path / "ivf")
    sc = LiveScorer(Engine.load(tmp_path / "ivf"), str(tmp_path / "store"), vectors="disk")
    try:
        _stream(sc, artefacts.trajectories)
        sc.add_validation("positive", synth(12, True, seed=9, prefix="late")[-1])
        np.testing.assert_allclose(sc.pairs.scores, pair_scores(sc.engine.index, sc.pairs.vectors), rtol=0, atol=1e-6)
    finally:
        sc.close()


@pytest.mark.parametrize("first, then", [("memory", "disk"), ("disk", "memory")])
def test_a_store_reopens_in_the_other_mode_to_the_same_state(artefacts, tmp_path, first, then):  # noqa: F811
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"), vectors=first)
    _stream(sc, artefacts.trajectories)
    sc.add_validation("positive", artefacts.validation[2])
    means, vectors = sorted(sc.pairs.means()), sc.pairs.vectors.copy()
    sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"), vectors=then)
    try:
        assert sorted(sc.pairs.means()) == means and np.array_equal(sc.pairs.vectors, vectors)
        t = artefacts.trajectories[-1]
        assert sc.submit([(t.trajectory_id, 2, t.obs[2], t.action[2])])[0].result(30).duplicate
        sc.remove_validation("positive", artefacts.validation[2].trajectory_id)
        ref = Engine.load(artefacts.index)
        want = {r.trajectory_id: r.score for r in ref.rank(artefacts.trajectories)[0]}
        got = {r.trajectory_id: r.score for r in sc.ranking()[0]}
        np.testing.assert_allclose([got[k] for k in want], list(want.values()), rtol=0, atol=1e-6)
    finally:
        sc.close()


def test_a_full_disk_refuses_the_change_before_the_set_changes(artefacts, tmp_path):  # noqa: F811
    """With the vectors on disk a validation change folds the log first: a fold that fails (ENOSPC) ends the
    call with nothing changed and the server scoring, not out of service with a set the store does not hold."""
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"), vectors="disk")
    try:
        _stream(sc, artefacts.trajectories[:3])
        before = sorted(sc.pairs.means())
        real = sc.store.folded_for_reading

        def full():
            raise OSError(errno.ENOSPC, "No space left on device")
        sc.store.folded_for_reading = full
        with pytest.raises(OSError):
            sc.add_validation("positive", artefacts.validation[2])
        with pytest.raises(OSError):
            sc.remove_validation("positive", "val_0")
        assert sc.pairs.broken is None and sc.engine.index.n_trajectories("positive") == 2
        assert sorted(sc.pairs.means()) == before
        sc.store.folded_for_reading = real
        sc.add_validation("positive", artefacts.validation[2])  # (the disk has room again)
        assert sc.engine.index.n_trajectories("positive") == 3
    finally:
        sc.close()


def test_qoq_serve_vectors_disk(artefacts, tmp_path):  # noqa: F811
    from qoq.client import connect

    proc, addr = start_subprocess(artefacts.index, tmp_path / "store", "--insecure", "--vectors", "disk")
    try:
        with connect(addr) as c:
            scoring._stream_all(c, artefacts.trajectories[:3])
            c.add_validation(artefacts.validation[2].trajectory_id, artefacts.validation[2].obs,
                             artefacts.validation[2].action)
            info = c.info()
            assert info.stored_vectors == "disk" and info.n_positive_trajectories == 3
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)


def _corrupt_first_vector_chunk(sc: LiveScorer):
    """Flip a byte of the vector column's first chunk; returns what puts it back."""
    sc.store.flush()
    chunk = next(p for p in (sc.store.dir / "pairs.zarr" / "vector").rglob("*") if p.is_file() and p.name == "0")
    good = chunk.read_bytes()
    data = bytearray(good)
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    return lambda: chunk.write_bytes(good)


def test_a_failed_read_during_an_add_refuses_it_with_nothing_changed(artefacts, tmp_path, monkeypatch):  # noqa: F811
    """The flat add's product is made before the set changes: a damaged vector chunk is DATA_LOSS for that call
    (the server goes on scoring, the set as it was), an I/O error stays an I/O error, and blocks that do not cover
    every stored pair are refused rather than leaving some maxes behind."""
    from qoq.indexer.errors import CorruptArtefact

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"), vectors="disk")
    try:
        _stream(sc, artefacts.trajectories[:3])
        before = sorted(sc.pairs.means())
        mend = _corrupt_first_vector_chunk(sc)
        with pytest.raises(CorruptArtefact, match="vector: corrupt chunk data"):
            sc.add_validation("positive", artefacts.validation[2])
        mend()
        real = sc.store.read_vector_blocks

        def eio(*a, **k):
            raise OSError(errno.EIO, "Input/output error")
            yield
        monkeypatch.setattr(sc.store, "read_vector_blocks", eio)
        with pytest.raises(OSError, match="Input/output error"):
            sc.add_validation("positive", artefacts.validation[2])
        monkeypatch.setattr(sc.store, "read_vector_blocks", lambda n, b: real(n - 1, b))  # (one row short)
        with pytest.raises(RuntimeError, match="cover"):
            sc.add_validation("positive", artefacts.validation[2])
        assert sc.pairs.broken is None and sc.engine.index.n_trajectories("positive") == 2
        assert sorted(sc.pairs.means()) == before
        t = artefacts.trajectories[3]  # (and it scores on)
        assert sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30).n_pairs == 1
    finally:
        sc.close()


def test_a_failed_read_during_a_removal_refuses_it_with_nothing_changed(artefacts, tmp_path, monkeypatch):  # noqa: F811
    """A flat set's removal is searched in a copy with the removal made, before the set changes: a damaged vector
    chunk or an I/O error refuses that call, the server scoring on with the set as it was (it stopped scoring)."""
    from qoq.indexer.errors import CorruptArtefact

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"), vectors="disk")
    try:
        _stream(sc, artefacts.trajectories[:3])
        before = sorted(sc.pairs.means())
        gone = artefacts.validation[0].trajectory_id
        mend = _corrupt_first_vector_chunk(sc)
        with pytest.raises(CorruptArtefact, match="vector: corrupt chunk data"):
            sc.remove_validation("positive", gone)
        mend()

        def eio(*a, **k):
            raise OSError(errno.EIO, "Input/output error")
            yield
        real = sc.store.read_vector_blocks
        monkeypatch.setattr(sc.store, "read_vector_blocks", eio)
        with pytest.raises(OSError, match="Input/output error"):
            sc.remove_validation("positive", gone)
        assert sc.pairs.broken is None and sc.engine.index.n_trajectories("positive") == 2
        assert sorted(sc.pairs.means()) == before
        monkeypatch.setattr(sc.store, "read_vector_blocks", real)
        sc.remove_validation("positive", gone)  # (mended: it goes, to what a rescoring from scratch gives)
        from qoq.indexer import live

        vec = np.concatenate([b for _, b in sc.store.vector_blocks()])
        pos, _ = live.recompute(vec, sc.engine.index, "positive")
        np.testing.assert_allclose(sc.pairs.maxes()[0], pos, rtol=0, atol=1e-6)
        assert sc.engine.index.n_trajectories("positive") == 1 and sc.pairs.broken is None
    finally:
        sc.close()
