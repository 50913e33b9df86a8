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
