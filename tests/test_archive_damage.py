"""Damaged archives as users bring them (a partial copy, a truncated download): one-line errors or a
warning naming what is missing -- never a traceback, never zeros read without a word. Both readers:
``qoq rank``'s (qoq.indexer.formats) and the station's (qoq.client.archive)."""
from __future__ import annotations

import logging
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import synthetic_trajectories
from qoq.client.archive import ArchiveError, read_demos
from qoq.indexer.errors import QoQError
from qoq.indexer.formats import read
from qoq.indexer.storage import write_zarr


def _zip(store: Path, out: Path) -> Path:
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as f:
        for p in sorted(store.rglob("*")):
            if p.is_file():
                f.write(p, p.relative_to(store).as_posix())
    return out


@pytest.mark.parametrize("damage", ["empty", "truncated", "bad_crc"])
def test_a_damaged_zipped_store_is_a_one_line_error_in_both_readers(tmp_path, damage):
    """An empty or truncated .zarr.zip raised AttributeError ('ZipStore' object has no attribute '_zf':
    closing a zip that never opened hid the real error); a bad CRC raised zipfile.BadZipFile."""
    z = _zip(write_zarr(tmp_path / "a.zarr", synthetic_trajectories(3, t=6)), tmp_path / "a.zarr.zip")
    data = z.read_bytes()
    if damage == "empty":
        z.write_bytes(b"")
    elif damage == "truncated":
        z.write_bytes(data[: len(data) // 2])
    else:
        with zipfile.ZipFile(z) as f:
            info = f.getinfo("data/obs/c/0/0")
        at = info.header_offset + 30 + len(info.filename) + info.file_size // 2  # (stored: the chunk's own bytes)
        z.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:])
    with pytest.raises(QoQError, match="a.zarr.zip"):
        read(z)
    with pytest.raises(ArchiveError, match="a.zarr.zip"):
        read_demos(z)


def test_chunks_missing_from_a_store_are_warned_of_in_both_readers(tmp_path, caplog):
    """A chunk file missing (a partial rsync of a diffusion-policy store) was read as zeros, silently."""
    import zarr

    rng = np.random.default_rng(0)
    root = zarr.open_group(str(tmp_path / "rb.zarr"), mode="w", zarr_format=2)
    root.create_array("data/obs", data=rng.normal(size=(400, 3)).astype("f4") + 5, chunks=(100, 3))
    root.create_array("data/action", data=rng.normal(size=(400, 2)).astype("f4"), chunks=(100, 2))
    root.create_array("meta/episode_ends", data=np.array([200, 400]))
    (tmp_path / "rb.zarr" / "data" / "obs" / "2.0").unlink()
    for reader in (read, read_demos):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            reader(tmp_path / "rb.zarr")
        msgs = [r.getMessage() for r in caplog.records]
        assert any("data/obs: 1 of its 4 chunks are missing" in m for m in msgs), (reader, msgs)
        assert not any("data/action" in m for m in msgs)


def test_qoq_writes_every_chunk_so_its_own_all_zero_rows_are_not_warned_of(tmp_path, caplog):
    """zarr 3 leaves out chunks of all zeros by default: a QoQ store with a resting robot's zero actions
    would have looked like a damaged copy."""
    trajs = synthetic_trajectories(2, t=5)
    for t in trajs:
        t.action[:] = 0.0
    store = write_zarr(tmp_path / "z.zarr", trajs)
    import zarr

    action = zarr.open_group(str(store), mode="r")["data/action"]
    assert action.nchunks_initialized == action.nchunks == 1
    with caplog.at_level(logging.WARNING):
        got = read(store)
        read_demos(store)
    assert not [r for r in caplog.records if "missing" in r.getMessage()]
    assert all((t.action == 0).all() for t in got)


def _hdf5(path: Path, demos: dict) -> Path:
    """A robomimic file: ``demos[name] = {"obs/state": array, "actions": array, ...}``."""
    import h5py

    with h5py.File(path, "w") as f:
        for name, arrays in demos.items():
            for key, value in arrays.items():
                f.create_dataset(f"data/{name}/{key}", data=value)
    return path


def test_the_station_reader_refuses_what_rank_refuses_in_an_hdf5_file(tmp_path):
    """qoq stream's reader raised ValueError (a 0-step demo), AttributeError (a camera group under obs/
    in a default read) and IndexError (a 0-d obs dataset)."""
    from qoq.indexer.storage import read_hdf5

    ok = {"obs/state": np.ones((3, 2)), "actions": np.ones((3, 1))}
    f = _hdf5(tmp_path / "cam.hdf5", {"demo_0": {**ok, "obs/cam/rgb": np.zeros((3, 4, 4))}})
    assert [(t, o.shape) for t, o, _ in read_demos(f)] == [("demo_0", (3, 2))]  # the group is not a low-dim key
    assert read_hdf5(f)[0].obs.shape == (3, 2)
    for name, demo, says in (("empty", {"obs/state": np.ones((0, 2)), "actions": np.ones((0, 1))}, "0"),
                             ("scalar", {"obs/state": np.ones((3, 2)), "obs/t": np.float64(1.0), "actions": np.ones((3, 1))},
                              "obs/t")):
        f = _hdf5(tmp_path / f"{name}.hdf5", {"demo_0": demo})
        keys = ["state", "t"] if name == "scalar" else None
        with pytest.raises(ArchiveError, match=says):
            read_demos(f, keys)
        with pytest.raises(QoQError, match=says):
            read(f, keys)


def test_the_station_reader_names_each_misplaced_hdf5_part(tmp_path):
    """Each part of robomimic's layout a file may hold as the wrong kind (a dataset for a group and the
    other way round), or lack: an ArchiveError naming it (the reader looks each part up once), never an
    AttributeError; a right file reads the same values as the indexer's reader."""
    import h5py

    from qoq.indexer.storage import read_hdf5

    rng = np.random.default_rng(0)
    good = {f"demo_{i}": {"obs/b": rng.normal(size=(4, 2)), "obs/a": rng.normal(size=(4,)),
                          "actions": rng.normal(size=(4, 3))} for i in range(3)}
    f = _hdf5(tmp_path / "good.hdf5", good)
    got, want = read_demos(f), read_hdf5(f)
    assert [t for t, _, _ in got] == [t.trajectory_id for t in want]
    for (_, o, a), t in zip(got, want):
        np.testing.assert_array_equal(o, t.obs)
        np.testing.assert_array_equal(a, t.action)
    ok = {"obs/state": np.ones((3, 2)), "actions": np.ones((3, 1))}
    cases = {"data_dataset": ("missing group 'data'", None), "demo_dataset": ("data/demo_0 lacks", None),
             "no_actions": ("data/demo_0 lacks", {"obs/state": np.ones((3, 2))}),
             "obs_dataset": ("data/demo_0/obs is a dataset", {"obs": np.ones((3, 2)), "actions": np.ones((3, 1))}),
             "actions_group": ("data/demo_0/actions is not an array", {"obs/state": np.ones((3, 2)),
                                                                     "actions/x": np.ones((3, 1))}),
             "key_group": ("data/demo_0/obs/state is not an array", {"obs/state/x": np.ones((3, 2)),
                                                                   "actions": np.ones((3, 1))})}
    for name, (says, demo) in cases.items():
        path = tmp_path / f"{name}.hdf5"
        if demo is None:
            with h5py.File(path, "w") as h:
                h.create_dataset("data" if name == "data_dataset" else "data/demo_0", data=np.ones(3))
        else:
            _hdf5(path, {"demo_0": demo})
        with pytest.raises(ArchiveError, match=says):
            read_demos(path, ["state"])
    with pytest.raises(ArchiveError, match=r"lacks keys \['gone'\]"):
        read_demos(_hdf5(tmp_path / "keys.hdf5", {"demo_0": ok}), ["gone"])


def test_demos_are_read_in_robomimic_order_and_an_upper_case_suffix_is_hdf5(tmp_path):
    """demo_002 came after demo_10 ((length, name) order); OK.HDF5 was "unknown archive format"."""
    ok = {"obs/state": np.ones((3, 2)), "actions": np.ones((3, 1))}
    f = _hdf5(tmp_path / "pad.HDF5", {n: ok for n in ("demo_10", "demo_002", "demo_1")})
    want = ["demo_1", "demo_002", "demo_10"]
    assert [t.trajectory_id for t in read(f)] == want and [t for t, _, _ in read_demos(f)] == want


def test_values_a_step_cannot_have_are_refused_naming_the_archive(tmp_path, recwarn):
    """Dims of width 0 trained a policy on nothing (loss 0 -> 0); finite float64 past float32's range was
    called NaN/Inf after a numpy RuntimeWarning; a 0-d mask raised TypeError."""
    import h5py

    for name, demo, says in (("w0", {"obs/state": np.ones((3, 0)), "actions": np.ones((3, 1))}, "obs dim 0"),
                             ("a0", {"obs/state": np.ones((3, 2)), "actions": np.ones((3, 0))}, "action dim 0"),
                             ("big", {"obs/state": np.full((3, 2), 1e300), "actions": np.ones((3, 1))}, "float32's range")):
        f = _hdf5(tmp_path / f"{name}.hdf5", {"demo_0": demo})
        with pytest.raises(QoQError, match=f"{name}.hdf5: trajectory demo_0: .*{says}"):
            read(f)
        with pytest.raises(ArchiveError, match=f"{name}.hdf5: demo 'demo_0'.*{says}"):  # the station's reader
            read_demos(f)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    f = _hdf5(tmp_path / "mask.hdf5", {"demo_0": {"obs/state": np.ones((3, 2)), "actions": np.ones((3, 1))}})
    with h5py.File(f, "a") as h:
        h.create_dataset("mask/one", data=np.bytes_("demo_0"))
    assert [t.trajectory_id for t in read(f, filter_key="one")] == ["demo_0"]


def test_episode_ends_that_are_not_whole_numbers_are_refused_by_both_readers(tmp_path):
    """[10.7, 25.2, 40] was read as [10, 25, 40]."""
    import zarr

    root = zarr.open_group(str(tmp_path / "f.zarr"), mode="w", zarr_format=3)
    root.create_array("data/obs", data=np.ones((40, 3), "f4"))
    root.create_array("data/action", data=np.ones((40, 2), "f4"))
    root.create_array("meta/episode_ends", data=np.array([10.7, 25.2, 40.0]))
    with pytest.raises(QoQError, match="whole numbers"):
        read(tmp_path / "f.zarr")
    with pytest.raises(ArchiveError, match="whole numbers"):
        read_demos(tmp_path / "f.zarr")


def test_index_build_reads_both_validation_archives_before_featurizing_and_names_the_bad_one(tmp_path, monkeypatch,
                                                                                             capsys):
    """A missing or bad --negative was found only after the whole positive set was featurized (minutes for a
    transformer), and "trajectory demo_0: obs has NaN/Inf" did not say which of two archives held it."""
    from qoq.cli.main import main
    from qoq.indexer.engine import Engine
    from qoq.indexer.storage import write_hdf5

    val, ckpt = write_hdf5(tmp_path / "val.hdf5", synthetic_trajectories(2, t=6)), tmp_path / "p.pt"
    assert main(["train", "--archive", str(val), "--policy", "mlp", "--steps", "2", "--out", str(ckpt)]) == 0
    calls = []
    real = Engine.add_validation
    monkeypatch.setattr(Engine, "add_validation", lambda self, *a, **kw: calls.append(a[1:]) or real(self, *a, **kw))
    bad = synthetic_trajectories(2, t=6)
    bad[0].obs[2, 0] = np.nan
    neg = write_hdf5(tmp_path / "neg.hdf5", bad)
    for negative, says in ((tmp_path / "nosuch.hdf5", "no such"), (neg, "neg.hdf5: trajectory demo_0: obs has NaN")):
        assert main(["index", "build", "--policy", "mlp", "--checkpoint", str(ckpt), "--validation", str(val),
                     "--negative", str(negative), "--out", str(tmp_path / "idx")]) != 0
        assert says in capsys.readouterr().err and not calls


def test_a_store_named_like_a_zip_file_is_refused_as_an_output(tmp_path, capsys):
    """qoq import / eval make-paired to X.zarr.zip wrote a folder of that name (beside X.zarr.zip_validation.zarr)."""
    from qoq.cli.main import main
    from qoq.indexer.storage import write_hdf5

    src = write_hdf5(tmp_path / "a.hdf5", synthetic_trajectories(2, t=4))
    assert main(["import", str(src), str(tmp_path / "x.zarr.zip")]) == 2
    assert "not a .zip" in capsys.readouterr().err and not (tmp_path / "x.zarr.zip").exists()
