"""Contexts of streamed trajectories: the observations recorded before step 0 of a demonstration cut out of a
longer recording (``Pair.context``), which a policy with history H > 1 sees in its first H - 1 windows.

One small JSON file per trajectory, ``STORE/contexts/<sha256 of the id>.json`` (the id, the rows, a crc32 of
them), written by temp file + rename before the trajectory's step 0 is queued -- so before that pair can be
acknowledged -- and read back when a window has to be rebuilt (after a restart or a failed batch). A step 0
queued without a context removes a file left by one that was refused or never stored."""
from __future__ import annotations

import hashlib
import json
import os
import zlib
from pathlib import Path

import numpy as np

from qoq.indexer.errors import CorruptArtefact
from qoq.indexer.files import fsync_dir, write_json_atomic

DIR = "contexts"


def _path(store_dir: Path, tid: str) -> Path:
    return store_dir / DIR / f"{hashlib.sha256(tid.encode()).hexdigest()}.json"


def _crc(tid: str, rows: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(rows, np.float32).tobytes(), zlib.crc32(tid.encode()))


def write_context(store_dir: Path, tid: str, rows: np.ndarray, fsync: bool = False) -> None:
    path = _path(store_dir, tid)
    path.parent.mkdir(exist_ok=True)
    rows = np.ascontiguousarray(rows, np.float32)
    write_json_atomic(path, {"trajectory_id": tid, "context": rows.tolist(), "crc32": _crc(tid, rows)},
                      fsync=fsync, indent=None)
    if fsync:
        fsync_dir(path.parent)


def read_context(store_dir: Path, tid: str, obs_dim: int | None) -> np.ndarray | None:
    """The stored context of ``tid`` (``[C, obs_dim]``), or None; CorruptArtefact for a damaged file."""
    path = _path(store_dir, tid)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as e:
        raise CorruptArtefact(f"{path}: the context of trajectory {tid!r} is unreadable ({e})") from None
    try:
        rows = np.asarray(raw["context"], np.float32)
        ok = raw["trajectory_id"] == tid and raw["crc32"] == _crc(tid, rows) and rows.ndim == 2 \
            and (obs_dim is None or rows.shape[1] == obs_dim)
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise CorruptArtefact(f"{path}: the context of trajectory {tid!r} is damaged (its checksum, id or shape "
                              "does not match)")
    return rows


def drop_context(store_dir: Path, tid: str, fsync: bool = False) -> None:
    path = _path(store_dir, tid)
    try:
        os.unlink(path)
    except FileNotFoundError:
        return
    if fsync:
        fsync_dir(path.parent)
