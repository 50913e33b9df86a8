"""A pair store knows its own validation snapshot and its own rows (found by a durability review): a
foreign or older index in STORE/index, a lost state.json, a damaged standalone index and a disk that
fills while the first pair creates the arrays each end in a clear error, never a silent rescoring, a
wiped store or a server failing every pair until restarted."""
from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from qoq.cli.main import main
from qoq.indexer.engine import Engine
from qoq.indexer.errors import CorruptArtefact
from qoq.indexer.storage import write_zarr
from qoq.server.core import LiveScorer
from server_fixtures import artefacts, synth  # noqa: F401


def _stream(sc, trajs):
    for t in trajs:
        [f.result(30) for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])]


@pytest.fixture
def store(artefacts, tmp_path):
    s = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts.index), str(s))
    _stream(sc, synth(3, seed=4))
    sc.add_validation("positive", synth(1, True, seed=77, prefix="added")[0])  # acknowledged: version 2
    sc.close()
    return s


def test_an_index_built_into_a_store_is_refused_and_one_put_there_is_not_served(artefacts, store, tmp_path, capsys):
    """`qoq index build --out STORE/index` replaced the store's snapshot (the AddValidation gone, every score
    rescored against the other set, rc 0); the restart called it the store's own."""
    write_zarr(tmp_path / "other.zarr", synth(1, False, seed=5, prefix="foreign"))
    build = ["index", "build", "--policy", "mlp", "--checkpoint", str(artefacts.checkpoint), "--validation",
             str(tmp_path / "other.zarr"), "--proj-dim", "256", "--out"]
    before = json.loads((store / "index/index.json").read_text())
    assert main(build + [str(store / "index")]) == 2
    assert "is inside the pair store" in capsys.readouterr().err
    assert json.loads((store / "index/index.json").read_text()) == before
    # the same index put there by hand (cp -r): refused at the open, not adopted
    assert main(build + [str(tmp_path / "foreign_ix")]) == 0
    shutil.copytree(store / "index", tmp_path / "own_snapshot")
    shutil.rmtree(store / "index")
    shutil.copytree(tmp_path / "foreign_ix", store / "index")
    with pytest.raises(CorruptArtefact, match="this validation snapshot is no store's .an index another tool wrote."):
        LiveScorer(Engine.load(artefacts.index), str(store))
    # ... an older snapshot of the store itself (a backup restored)
    shutil.rmtree(store / "index")
    shutil.copytree(tmp_path / "own_snapshot", store / "index")
    old = json.loads((store / "index/index.json").read_text())
    old["meta"]["store_version"] = 1
    (store / "index/index.json").write_text(json.dumps(old))
    with pytest.raises(CorruptArtefact, match="version 1, older than the store's last commit"):
        LiveScorer(Engine.load(artefacts.index), str(store))


def test_a_snapshot_newer_than_the_commit_is_still_taken_as_a_crash_inside_a_snapshot(artefacts, store):
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    n, ranking = sc.store.state.n_pairs, sc.ranking()[0]
    sc.close()
    m = json.loads((store / "index/index.json").read_text())
    m["meta"]["store_version"] += 1  # (what a kill between the snapshot and the commit leaves)
    (store / "index/index.json").write_text(json.dumps(m))
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        again = sc.ranking()[0]  # (the maxes recomputed: float noise, not a 6th decimal rounded alike)
        assert sc.store.state.n_pairs == n and [r.trajectory_id for r in again] == [r.trajectory_id for r in ranking]
        np.testing.assert_allclose([r.score for r in again], [r.score for r in ranking], rtol=0, atol=1e-6)
    finally:
        sc.close()


def test_a_store_that_lost_its_state_json_refuses_to_open_rather_than_start_empty(artefacts, store):
    """It opened with 0 pairs and the next pair replaced every array (51 acknowledged pairs gone, no error)."""
    (store / "state.json").unlink()
    size = sum(f.stat().st_size for f in (store / "pairs.zarr").rglob("*") if f.is_file())
    with pytest.raises(CorruptArtefact, match="holds .* rows but .*state.json names no stored pairs"):
        LiveScorer(Engine.load(artefacts.index), str(store))
    assert sum(f.stat().st_size for f in (store / "pairs.zarr").rglob("*") if f.is_file()) == size


def test_a_damaged_standalone_index_is_refused(artefacts, tmp_path):
    """A flipped bit in a vector of `qoq index build`'s output was served: pair scores of 2.4e35, rc 0."""
    from qoq.indexer.index import ValidationIndex

    ix = tmp_path / "ix"
    shutil.copytree(artefacts.index, ix)
    f = ix / "positive.faiss"
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0x40
    f.write_bytes(bytes(b))
    with pytest.raises(CorruptArtefact, match="positive.faiss: index file is damaged"):
        ValidationIndex.load(ix)


def test_a_disk_full_while_the_first_pair_creates_the_arrays_passes_when_there_is_room(artefacts, tmp_path,
                                                                                       monkeypatch):
    """The third array failed ENOSPC: two were kept, and every later pair failed INTERNAL (KeyError 'obs')."""
    import zarr

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"))
    try:
        t = synth(1, seed=1)[0]
        real, calls = zarr.Group.create_array, {"n": 0}

        def flaky(self, name, **kw):
            calls["n"] += 1
            if calls["n"] == 3:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(self, name, **kw)

        monkeypatch.setattr(zarr.Group, "create_array", flaky)
        with pytest.raises(OSError, match="No space left"):
            sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30)
        r = sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30)
        assert r.n_pairs == 1
    finally:
        sc.close()


def test_an_index_without_its_accelerator_file_loads_and_rebuilds_it(tmp_path):
    """The checksums named the IVF/HNSW file too, so an index missing it was refused, where it had been rebuilt
    from the vectors at the first search (a review)."""
    import numpy as np

    from qoq.indexer.index import IndexConfig, ValidationIndex

    rng = np.random.default_rng(0)
    v = rng.normal(size=(60, 8)).astype(np.float32)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    ix = ValidationIndex(8, "h", {}, IndexConfig("hnsw", hnsw_m=8))
    ix.add(v, "val_0")
    ix.rebuild()
    ix.save(tmp_path / "ix")
    want = ValidationIndex.load(tmp_path / "ix").max_ip(v[:3])
    ann = tmp_path / "ix" / "positive.hnsw.faiss"
    assert ann.exists()
    ann.unlink()
    np.testing.assert_allclose(ValidationIndex.load(tmp_path / "ix").max_ip(v[:3]), want, atol=1e-6)
    (tmp_path / "ix" / "positive.faiss").unlink()  # (the vectors themselves: refused)
    with pytest.raises(CorruptArtefact, match="positive.faiss: index file is missing"):
        ValidationIndex.load(tmp_path / "ix")


def test_inside_a_store_resolves_dotdot_and_takes_only_a_store_state(tmp_path, monkeypatch):
    """`--out ../ix` from inside a store was refused as inside it; an empty state.json of a project folder was
    taken for a store's (a review)."""
    from qoq.server.storedir import inside_a_store

    s = tmp_path / "store"
    (s / "index").mkdir(parents=True)
    (s / "state.json").write_text(json.dumps({"format": "qoq.pair_store/3"}))
    assert inside_a_store(s / "index") == s and inside_a_store(s / "x" / "y") == s
    monkeypatch.chdir(s)
    assert inside_a_store(Path("../ix")) is None and inside_a_store(Path("index")) == s
    proj = tmp_path / "project"
    proj.mkdir()
    (proj / "state.json").write_text("")
    assert inside_a_store(proj / "ix") is None


def test_a_newer_snapshot_of_another_store_is_not_taken_for_a_crash_inside_this_ones(artefacts, store, tmp_path):
    """A snapshot whose version is past the store's commit is what a kill between a snapshot and its commit
    leaves, so one copied from another store (same config, more validation changes) was served as this one's
    (the diff review). Each store has a random id that its snapshots carry."""
    other = tmp_path / "other"
    sc = LiveScorer(Engine.load(artefacts.index), str(other))
    for k in range(3):  # (version 4: past this store's 2)
        sc.add_validation("positive", synth(1, True, seed=90 + k, prefix=f"o{k}")[0])
    sc.close()
    ids = {json.loads((s / "state.json").read_text())["store_id"] for s in (store, other)}
    assert len(ids) == 2 and "" not in ids
    shutil.rmtree(store / "index")
    shutil.copytree(other / "index", store / "index")
    with pytest.raises(CorruptArtefact, match="this validation snapshot is store [0-9a-f]{16}'s, not this store's"):
        LiveScorer(Engine.load(artefacts.index), str(store))


def test_a_store_written_before_store_ids_opens_and_keeps_none(artefacts, store):
    """Stores QoQ wrote before the id: no id in state.json nor in their snapshots; they open as before."""
    st = json.loads((store / "state.json").read_text())
    from qoq.server.storestate import CHECKSUM, state_checksum

    st.pop(CHECKSUM)
    st.pop("store_id")
    st[CHECKSUM] = state_checksum({k: v for k, v in st.items()})
    (store / "state.json").write_text(json.dumps(st))
    m = json.loads((store / "index/index.json").read_text())
    m["meta"].pop("store_id")
    (store / "index/index.json").write_text(json.dumps(m))
    st_digest = __import__("qoq.server.storestate", fromlist=["index_digest"]).index_digest(store / "index")
    st = json.loads((store / "state.json").read_text())
    st.pop(CHECKSUM)
    st["index_digest"] = st_digest
    st[CHECKSUM] = state_checksum(st)
    (store / "state.json").write_text(json.dumps(st))
    sc = LiveScorer(Engine.load(artefacts.index), str(store))
    try:
        assert sc.store.state.store_id == "" and sc.store.state.n_pairs > 0
    finally:
        sc.close()
