"""The validation index: FAISS inner-product indexes over unit gradient vectors of the positive
(good demonstrations, successful rollouts) and the negative (failed rollouts) validation sets.

Each vector's FAISS id maps back to (set, trajectory id, step). Searches may run concurrently;
mutations (add/remove) are exclusive. ``save`` writes a snapshot atomically (temp dir + rename).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import faiss
import numpy as np

from .errors import ConfigMismatch, CorruptArtefact, EmptyIndex, InvalidInput, NotFound

SETS = ("positive", "negative")
MANIFEST = "index.json"
FORMAT = "qoq.index/1"


class RWLock:
    """Many readers or one writer."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._readers = 0
        self._writer = False

    @contextmanager
    def read(self) -> Iterator[None]:
        with self._cond:
            while self._writer:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                self._cond.notify_all()

    @contextmanager
    def write(self) -> Iterator[None]:
        with self._cond:
            while self._writer or self._readers:
                self._cond.wait()
            self._writer = True
        try:
            yield
        finally:
            with self._cond:
                self._writer = False
                self._cond.notify_all()


@dataclass
class _Set:
    index: faiss.IndexIDMap2
    rows: dict[int, tuple[str, int]]  # faiss id -> (trajectory id, step)


class ValidationIndex:
    def __init__(self, dim: int, config_hash: str, meta: dict | None = None) -> None:
        self.dim = dim
        self.config_hash = config_hash
        self.meta = dict(meta or {})
        self._sets = {s: _Set(faiss.IndexIDMap2(faiss.IndexFlatIP(dim)), {}) for s in SETS}
        self._next_id = 0
        self.lock = RWLock()

    # ---- queries -------------------------------------------------------------------------
    def size(self, which: str = "positive") -> int:
        return self._sets[which].index.ntotal

    def trajectories(self, which: str = "positive") -> list[str]:
        return sorted({t for t, _ in self._sets[which].rows.values()})

    def max_ip(self, queries: np.ndarray, which: str = "positive") -> np.ndarray:
        """Max inner product of each query with the set (eq. 7)."""
        q = self._check(queries)
        with self.lock.read():
            s = self._sets[which]
            if s.index.ntotal == 0:
                raise EmptyIndex(f"the {which} validation set is empty")
            d, _ = s.index.search(q, 1)
        return d[:, 0].astype(np.float64)

    def mean_ip(self, queries: np.ndarray, which: str = "positive") -> np.ndarray:
        """Mean inner product over the set (the CUPID/DataMIL-style average), = q . mean(v)."""
        q = self._check(queries)
        with self.lock.read():
            v = self.vectors(which)
        if len(v) == 0:
            raise EmptyIndex(f"the {which} validation set is empty")
        return q.astype(np.float64) @ v.astype(np.float64).mean(0)

    def vectors(self, which: str = "positive") -> np.ndarray:
        s = self._sets[which]
        ids = np.fromiter(s.rows.keys(), dtype=np.int64, count=len(s.rows))
        if len(ids) == 0:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([s.index.reconstruct(int(i)) for i in ids])

    def n_trajectories(self, which: str = "positive") -> int:
        return len(self.trajectories(which))

    # ---- mutation ------------------------------------------------------------------------
    def add(self, vectors: np.ndarray, trajectory_id: str, steps: np.ndarray | None = None, which: str = "positive") -> np.ndarray:
        v = self._check(vectors)
        if which not in SETS:
            raise InvalidInput(f"validation set must be one of {SETS}, got {which!r}")
        steps = np.arange(len(v)) if steps is None else np.asarray(steps)
        with self.lock.write():
            s = self._sets[which]
            if trajectory_id in {t for t, _ in s.rows.values()}:
                raise InvalidInput(f"trajectory {trajectory_id!r} is already in the {which} validation set")
            ids = np.arange(self._next_id, self._next_id + len(v), dtype=np.int64)
            self._next_id += len(v)
            s.index.add_with_ids(v, ids)
            s.rows.update({int(i): (trajectory_id, int(st)) for i, st in zip(ids, steps)})
        return ids

    def remove(self, trajectory_id: str, which: str = "positive") -> int:
        with self.lock.write():
            s = self._sets[which]
            ids = [i for i, (t, _) in s.rows.items() if t == trajectory_id]
            if not ids:
                raise NotFound(f"trajectory {trajectory_id!r} is not in the {which} validation set")
            s.index.remove_ids(np.asarray(ids, dtype=np.int64))
            for i in ids:
                del s.rows[i]
        return len(ids)

    def _check(self, v: np.ndarray) -> np.ndarray:
        v = np.ascontiguousarray(v, dtype=np.float32)
        if v.ndim != 2 or v.shape[1] != self.dim:
            raise InvalidInput(f"vectors must be [N, {self.dim}], got {v.shape}")
        if not np.isfinite(v).all():
            raise InvalidInput("vectors contain NaN/Inf")
        return v

    # ---- persistence ---------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
        try:
            with self.lock.read():
                manifest = {"format": FORMAT, "dim": self.dim, "config_hash": self.config_hash,
                            "next_id": self._next_id, "meta": self.meta, "sets": {}}
                for name, s in self._sets.items():
                    faiss.write_index(s.index, str(tmp / f"{name}.faiss"))
                    manifest["sets"][name] = {"ntotal": s.index.ntotal,
                                              "rows": [[i, t, st] for i, (t, st) in s.rows.items()]}
            (tmp / MANIFEST).write_text(json.dumps(manifest))
            if directory.exists():
                old = directory.with_name(f".{directory.name}.old")
                shutil.rmtree(old, ignore_errors=True)
                os.replace(directory, old)
                os.replace(tmp, directory)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, directory)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, expect_hash: str | None = None) -> "ValidationIndex":
        directory = Path(directory)
        mpath = directory / MANIFEST
        if not mpath.exists():
            raise InvalidInput(f"{directory}: not a QoQ index (no {MANIFEST})")
        try:
            manifest = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CorruptArtefact(f"{mpath}: corrupt manifest ({e})") from e
        if manifest.get("format") != FORMAT:
            raise CorruptArtefact(f"{mpath}: unknown index format {manifest.get('format')!r}")
        if expect_hash is not None and manifest["config_hash"] != expect_hash:
            raise ConfigMismatch(f"{directory}: index config hash {manifest['config_hash']} != {expect_hash}")
        out = cls(manifest["dim"], manifest["config_hash"], manifest.get("meta"))
        out._next_id = manifest["next_id"]
        for name in SETS:
            fpath = directory / f"{name}.faiss"
            try:
                idx = faiss.read_index(str(fpath))
            except Exception as e:
                raise CorruptArtefact(f"{fpath}: unreadable FAISS index ({e})") from e
            info = manifest["sets"][name]
            if idx.ntotal != info["ntotal"] or idx.d != out.dim:
                raise CorruptArtefact(f"{fpath}: holds {idx.ntotal} vectors of dim {idx.d}, manifest says {info['ntotal']} of dim {out.dim}")
            out._sets[name] = _Set(faiss.downcast_index(idx) if not isinstance(idx, faiss.IndexIDMap2) else idx,
                                   {int(i): (t, int(st)) for i, t, st in info["rows"]})
        return out
