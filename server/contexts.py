"""Contexts of streamed trajectories: the observations recorded before step 0 of a demonstration cut out of a
longer recording (``Pair.context``), which a policy with history H > 1 sees in its first H - 1 windows.

One small JSON file per trajectory, ``STORE/contexts/<sha256 of the id>.json`` (the id, the rows, a crc32 of
them), written by temp file + rename before the trajectory's step 0 is queued -- so before that pair can be
acknowledged -- and read back when a window has to be rebuilt (after a restart or a failed batch). A step 0
queued without a context removes a file left by one that was refused or never stored, a discard its
trajectory's (a discarded id takes no pair again); a temp file a kill left is swept when the store opens."""
from __future__ import annotations

import hashlib
import json
import os
import re
import zlib
from pathlib import Path

import numpy as np

from qoq.indexer.errors import CorruptArtefact
from qoq.indexer.files import fsync_dir, write_json_atomic

DIR = "contexts"
NAME = re.compile(r"\.?[0-9a-f]{64}\.json(\.([0-9]+-[0-9a-f]{8}\.)?tmp)?")  # a context file, or its temp
#   file (a kill mid-write; without the writer's pid-random part before 2026-12-25)


def _name(tid: str) -> str:
    return f"{hashlib.sha256(tid.encode()).hexdigest()}.json"


def _crc(tid: str, rows: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(rows, np.float32).tobytes(), zlib.crc32(tid.encode()))


class ContextFiles:
    """The store's context files; which exist is kept in memory (listed at open), so a trajectory without a
    context costs no file system call. Called under the scorer's ``_qlock`` (writes) or for one trajectory
    whose window is rebuilt (reads)."""

    def __init__(self, store_dir: Path, fsync: bool = False) -> None:
        self.dir, self.fsync = Path(store_dir) / DIR, fsync
        self._names: set[str] = set()
        for n in os.listdir(self.dir) if self.dir.is_dir() else ():
            if not n.startswith("."):
                self._names.add(n)
            elif n.endswith(".tmp") and NAME.fullmatch(n):  # left by a write a kill cut short (ours: locked)
                (self.dir / n).unlink(missing_ok=True)

    def write(self, tid: str, rows: np.ndarray) -> None:
        name = _name(tid)
        self.dir.mkdir(exist_ok=True)
        rows = np.ascontiguousarray(rows, np.float32)
        write_json_atomic(self.dir / name, {"trajectory_id": tid, "context": rows.tolist(), "crc32": _crc(tid, rows)},
                          fsync=self.fsync, indent=None)
        if self.fsync:
            fsync_dir(self.dir)
        self._names.add(name)

    def drop(self, tid: str) -> None:
        name = _name(tid)
        if name not in self._names:
            return
        (self.dir / name).unlink(missing_ok=True)
        self._names.discard(name)
        if self.fsync:
            fsync_dir(self.dir)

    def read(self, tid: str, obs_dim: int | None) -> np.ndarray | None:
        """The stored context of ``tid`` (``[C, obs_dim]``), or None; CorruptArtefact for a damaged file."""
        name = _name(tid)
        if name not in self._names:
            return None
        path = self.dir / name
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


def copy_files(src_store: Path, dst_store: Path, tids: list[str]) -> int:
    """Copy the context files of ``tids`` (those that have one) from one store's folder to another's, byte for byte
    (``qoq store compact``: a damaged one is said where a window needs it, as in the original). Returns how many."""
    src, dst, n = Path(src_store) / DIR, Path(dst_store) / DIR, 0
    if not src.is_dir():
        return 0
    for tid in tids:
        name = _name(tid)
        try:
            data = (src / name).read_bytes()
        except FileNotFoundError:
            continue
        dst.mkdir(exist_ok=True)
        (dst / name).write_bytes(data)
        n += 1
    return n
