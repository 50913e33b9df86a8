"""Flat / IVF / HNSW validation indexes: same API, exact where promised, removal everywhere."""
import json
import warnings

import numpy as np
import pytest

from conftest import synthetic_trajectories
from qoq.cli.main import main
from qoq.indexer.errors import EmptyIndex, InvalidInput, NotFound
from qoq.indexer.index import IndexConfig, ValidationIndex
from qoq.indexer.storage import write_zarr

DIM = 32


def _unit(n, seed):
    v = np.random.default_rng(seed).normal(size=(n, DIM)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _build(cfg, n_traj=20, per=150):
    ix = ValidationIndex(DIM, "h", {}, cfg)
    for i in range(n_traj):
        ix.add(_unit(per, i), f"t{i}", norms=np.random.default_rng(i).uniform(0.5, 2.0, per))
    return ix


@pytest.fixture(scope="module")
def queries():
    return _unit(200, 999)


@pytest.fixture(scope="module")
def flat():
    return _build(IndexConfig("flat"))


def test_ivf_with_all_lists_probed_is_exact(flat, queries):
    ix = _build(IndexConfig("ivf", nlist=16, nprobe=16))
    np.testing.assert_allclose(ix.max_ip(queries), flat.max_ip(queries), atol=1e-6)
    assert ix.ann_info()["kind"] == "ivf" and ix.ann_info()["nlist"] == 16


@pytest.mark.parametrize("cfg,min_recall", [(IndexConfig("ivf", nlist=32, nprobe=8), 0.6),
                                            (IndexConfig("hnsw", hnsw_m=16, ef_search=64), 0.95)])
def test_approximate_recall_and_never_above_truth(flat, queries, cfg, min_recall):
    ix = _build(cfg)
    got, truth = ix.max_ip(queries), flat.max_ip(queries)
    assert np.all(got <= truth + 1e-5)  # an approximate max is a lower bound
    assert np.mean(np.abs(got - truth) < 1e-6) >= min_recall
    np.testing.assert_allclose(ix.mean_ip(queries), flat.mean_ip(queries), atol=1e-9)  # mean stays exact


@pytest.mark.parametrize("kind", ["flat", "ivf", "hnsw"])
def test_removal_add_and_save_load_on_every_type(tmp_path, queries, kind):
    cfg = IndexConfig(kind, nlist=8, nprobe=8, hnsw_m=16, ef_search=256)
    ix = _build(cfg, n_traj=6, per=100)
    ix.max_ip(queries)  # builds the accelerator
    assert ix.remove("t2") == 100 and ix.remove("t4") == 100
    ix.add(_unit(50, 77), "late")
    ref = ValidationIndex(DIM, "h")
    for i in (0, 1, 3, 5):
        ref.add(_unit(100, i), f"t{i}")
    ref.add(_unit(50, 77), "late")
    np.testing.assert_allclose(ix.max_ip(queries), ref.max_ip(queries), atol=1e-5)
    np.testing.assert_allclose(ix.vectors(), ref.vectors())
    with pytest.raises(NotFound):
        ix.remove("t2")
    ix.save(tmp_path / "ix")
    manifest = json.loads((tmp_path / "ix/index.json").read_text())
    assert manifest["index_config"]["kind"] == kind
    back = ValidationIndex.load(tmp_path / "ix")
    assert back.index_config == cfg and back.trajectories() == ix.trajectories()
    np.testing.assert_allclose(back.max_ip(queries), ref.max_ip(queries), atol=1e-5)
    back.remove("late")
    assert back.size() == 400 and "late" not in back.trajectories()
    for v in (ix, back):  # the kept per-trajectory counts agree with the rows they summarise
        rows = v._sets["positive"].rows.values()
        assert v.trajectories() == sorted({t for t, _ in rows}) and v.n_trajectories() == len(v.trajectories())
    assert ix.trajectories() == ["late", "t0", "t1", "t3", "t5"] and back.n_trajectories() == 4


def test_small_ivf_set_searches_exactly_and_old_manifests_load_as_flat(tmp_path, queries):
    ix = ValidationIndex(DIM, "h", {}, IndexConfig("ivf", nlist=1024))
    with pytest.raises(EmptyIndex):
        ix.max_ip(queries)
    ix.add(_unit(40, 1), "a")  # 40 < 2 * 39 vectors: too few to train lists
    ref = ValidationIndex(DIM, "h")
    ref.add(_unit(40, 1), "a")
    np.testing.assert_array_equal(ix.max_ip(queries), ref.max_ip(queries))
    assert ix.ann_info()["exact_fallback"]
    ref.save(tmp_path / "old")
    m = json.loads((tmp_path / "old/index.json").read_text())
    del m["index_config"]
    (tmp_path / "old/index.json").write_text(json.dumps(m))
    assert ValidationIndex.load(tmp_path / "old").index_config.kind == "flat"
    with pytest.raises(InvalidInput, match="kind"):
        IndexConfig("lsh")
    with pytest.raises(InvalidInput, match="nprobe"):
        IndexConfig("ivf", nprobe=0)


def test_cli_index_build_type(tmp_path, capsys):
    write_zarr(tmp_path / "train.zarr", synthetic_trajectories(4, seed=1, t=12))
    write_zarr(tmp_path / "val.zarr", synthetic_trajectories(8, good=True, seed=2, prefix="val", t=12))
    assert main(["train", "--archive", str(tmp_path / "train.zarr"), "--policy", "mlp", "--out", str(tmp_path / "p.pt"),
                 "--steps", "10", "--width", "16"]) == 0
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", str(tmp_path / "p.pt"), "--validation",
                 str(tmp_path / "val.zarr"), "--out", str(tmp_path / "ix"), "--proj-dim", "32",
                 "--index-type", "hnsw", "--hnsw-m", "8"]) == 0
    assert "(hnsw)" in capsys.readouterr().out
    assert (tmp_path / "ix/positive.hnsw.faiss").exists()
    assert main(["rank", "--index", str(tmp_path / "ix"), "--archive", str(tmp_path / "train.zarr"),
                 "--out", str(tmp_path / "r.csv")]) == 0


@pytest.mark.parametrize("n_queries", [1, 2, 3, 4, 6, 7, 8, 17, 63, 200])
def test_flat_max_ip_matches_faiss_search_and_float64_brute_force(monkeypatch, n_queries):
    """The BLAS fast path of flat max_ip against FAISS's own search and a float64 brute force,
    after removals (ids no longer contiguous) and with the set split over several BLAS blocks."""
    import faiss

    import qoq.indexer.flat as flat_mod

    ix = _build(IndexConfig("flat"), n_traj=6, per=50)
    ix.remove("t2")
    q = _unit(n_queries, 7)
    truth = (q.astype(np.float64) @ ix.vectors().astype(np.float64).T).max(1)
    fast = ix.max_ip(q)
    ref = ix._sets["positive"].index.search(q, 1)[0][:, 0]
    np.testing.assert_allclose(fast, truth, atol=1e-6)
    np.testing.assert_allclose(fast, ref, atol=1e-6)
    monkeypatch.setattr(flat_mod, "FLAT_BLOCK_FLOATS", 7 * n_queries)  # 7 rows per block
    monkeypatch.setattr(flat_mod, "FLAT_BLAS_BELOW", 10_000)  # the BLAS path for every batch size
    np.testing.assert_allclose(ix.max_ip(q), truth, atol=1e-6)
    ro = q.copy()
    ro.setflags(write=False)  # e.g. decoded from bytes
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_allclose(ix.max_ip(ro), truth, atol=1e-6)
    assert isinstance(faiss.downcast_index(ix._sets["positive"].index.index), faiss.IndexFlatIP)


@pytest.mark.parametrize("n_queries", [2, 3, 4, 6])
def test_flat_max_ip_takes_the_faster_small_batch_product_and_both_are_exact(monkeypatch, n_queries):
    """Groups of 3 query rows beat one sgemm 1.6-2.9x on one VM and lost 0.55x on another: the path is
    timed once per batch size and set size, and either gives the exact maxima."""
    import qoq.indexer.flat as flat_mod

    ix = _build(IndexConfig("flat"), n_traj=6, per=50)
    q = _unit(n_queries, 11)
    truth = (q.astype(np.float64) @ ix.vectors().astype(np.float64).T).max(1)
    monkeypatch.setattr(flat_mod, "TUNE_MIN_FLOATS", 1)  # (the test's set is small)
    monkeypatch.setattr(flat_mod, "_plan", {})
    for grouped_wins in (True, False):
        calls = []
        for fn in ("_grouped", "_one_product"):
            real = getattr(flat_mod, fn)
            monkeypatch.setattr(flat_mod, fn, lambda qt, x, real=real, fn=fn: (calls.append(fn), real(qt, x))[1])
        flat_mod._plan.clear()
        monkeypatch.setattr(flat_mod, "_grouped_wins", lambda qt, xb, w=grouped_wins: w)
        np.testing.assert_allclose(ix.max_ip(q), truth, atol=1e-6)
        assert calls and set(calls) == {"_grouped" if grouped_wins else "_one_product"}
        monkeypatch.undo()
        monkeypatch.setattr(flat_mod, "TUNE_MIN_FLOATS", 1)
        monkeypatch.setattr(flat_mod, "_plan", {})
    np.testing.assert_allclose(ix.max_ip(q), truth, atol=1e-6)  # the real timing: one plan, then reused
    assert list(flat_mod._plan) == [(n_queries, int(np.log2(ix.vectors().size)))]
    plan = dict(flat_mod._plan)
    ix.max_ip(q)
    assert flat_mod._plan == plan
    timed = []
    monkeypatch.setattr(flat_mod.time, "perf_counter", lambda real=flat_mod.time.perf_counter: (timed.append(1), real())[1])
    for _ in range(flat_mod.RETUNE_CALLS):
        ix.max_ip(q)
    assert len(timed) == 8  # timed again once in RETUNE_CALLS calls (2 runs of 2 paths, start and end)


def test_flat_max_ip_of_no_queries_is_empty():
    ix = _build(IndexConfig("flat"), n_traj=2, per=10)
    out = ix.max_ip(np.zeros((0, ix.dim), np.float32))
    assert out.shape == (0,) and out.dtype == np.float64


_CUT_SAVE = r"""
import resource, signal, sys
import numpy as np
from qoq.indexer.index import IndexConfig, ValidationIndex
d, limit = sys.argv[1], int(sys.argv[2])
ix = ValidationIndex(32, "h", {}, IndexConfig("flat"))
ix.add(np.eye(32, dtype=np.float32)[np.arange(300) % 32], "t0")
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails EFBIG, as a full disk fails ENOSPC
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
try:
    ix.save(d)
except OSError as e:
    print("raised", e.errno)
else:
    print("saved")
"""


def test_a_snapshot_whose_faiss_file_fails_to_write_is_refused_not_swapped_in(tmp_path):
    """FAISS's writer ignored the failed flush at close: a full disk left a cut ``.faiss`` hashed into the
    manifest and swapped in (the server acknowledged the AddValidation; the store then would not open). The
    write fails for real here (a file-size limit: the last ~4 KB buffered by FAISS's fwrite never land)."""
    import subprocess
    import sys

    old = _build(IndexConfig("flat"), n_traj=2, per=10)
    d = tmp_path / "ix"
    old.save(d)
    size = (d / "positive.faiss").stat().st_size  # 20 vectors: far below the new file's 300
    out = subprocess.run([sys.executable, "-c", _CUT_SAVE, str(d), str(300 * 32 * 4 - 100)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "raised", out.stdout
    back = ValidationIndex.load(d)  # the old snapshot, whole
    assert back.size() == 20 and (d / "positive.faiss").stat().st_size == size
