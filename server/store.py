"""The durable pair store: every acknowledged pair of every station, in a zarr group.

Layout of ``STORE/``::

    pairs.zarr/  ids int64 [cap, 2]      (trajectory code = position in state.json's list, step)
                 obs f32 [cap, D]   action f32 [cap, A]   vector f32 [cap, dim]
                 maxes f64 [cap, 2]    (pos max, neg max; -inf without a negative set)
    state.json   format, config hash, dims, n_pairs (the commit mark), trajectory ids, finished ids
    (format /2: every chunk ends in a crc32c checksum; a bad chunk fails the open with the array named)
    index/       snapshot of the live validation index (ValidationIndex.save: temp dir + rename)

Arrays are preallocated in whole chunks; a micro-batch writes rows ``[n, n+b)`` and then commits by
replacing ``state.json`` atomically (temp file + rename). Rows past the commit mark are ignored on
open, so a crash (kill -9) mid-batch loses only pairs that were never acknowledged.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from zarr.codecs import Crc32cCodec

from qoq.indexer.errors import ConfigMismatch, CorruptArtefact, InvalidInput

FORMAT = "qoq.pair_store/2"      # /2: every chunk carries a crc32c checksum
FORMATS = ("qoq.pair_store/1", FORMAT)
STATE = "state.json"
CHUNK = 256          # growth quantum is CHUNK * 16 rows
CHUNK_BYTES = 1 << 16  # a micro-batch rewrites at most a chunk or two of each array
COLUMNS = ("ids", "maxes", "obs", "action", "vector")


@dataclass
class StoreState:
    config_hash: str
    dim: int
    obs_dim: int | None = None
    action_dim: int | None = None
    n_pairs: int = 0
    trajectories: list[str] = field(default_factory=list)
    finished: list[str] = field(default_factory=list)
    maxes_version: int = 0           # equals the index snapshot's meta['store_version'] when in sync
    index_digest: dict = field(default_factory=dict)  # sha256 of each index snapshot file at that version


class PairStore:
    """Append-only (plus in-place max rewrites) zarr store with an atomic commit mark.

    Not thread-safe by itself: the server core serialises writes under its lock."""

    def __init__(self, directory: str | os.PathLike, config_hash: str, dim: int) -> None:
        import zarr

        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        spath = self.dir / STATE
        if spath.exists():
            try:
                raw = json.loads(spath.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise CorruptArtefact(f"{spath}: corrupt store state ({e})") from e
            self.format = raw.pop("format", None)
            if self.format not in FORMATS:
                raise CorruptArtefact(f"{spath}: not a QoQ pair store")
            try:
                self.state = StoreState(**raw)
            except TypeError as e:
                raise CorruptArtefact(f"{spath}: corrupt store state ({e})") from e
            if self.state.n_pairs < 0 or len(set(self.state.trajectories)) != len(self.state.trajectories):
                raise CorruptArtefact(f"{spath}: corrupt store state (bad pair count or repeated trajectory ids)")
            if self.state.config_hash != config_hash:
                raise ConfigMismatch(f"store {self.dir} was written with config hash {self.state.config_hash}, "
                                     f"the engine has {config_hash}: use another --store or the matching index")
            if self.state.dim != dim:
                raise ConfigMismatch(f"store {self.dir} holds vectors of dim {self.state.dim}, the engine {dim}")
        else:
            self.format = FORMAT
            self.state = StoreState(config_hash, dim)
        try:
            self.root = zarr.open_group(str(self.dir / "pairs.zarr"), mode="a", zarr_format=3)
        except Exception as e:  # noqa: BLE001 -- any unreadable group metadata
            raise CorruptArtefact(f"{self.dir / 'pairs.zarr'}: unreadable zarr group ({e})") from e
        self.arrays: dict = {}
        if self.state.obs_dim is not None:
            for k in COLUMNS:
                try:
                    self.arrays[k] = self.root[k]
                except KeyError:
                    raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k}: pair array is missing") from None
                except Exception as e:  # noqa: BLE001 -- corrupt zarr.json
                    raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k}: unreadable array metadata ({e})") from e
            cap = self.capacity
            if any(a.shape[0] < self.state.n_pairs for a in self.arrays.values()):
                raise CorruptArtefact(f"{self.dir}: arrays hold fewer rows ({cap}) than committed ({self.state.n_pairs})")
            self._check_chunks()
        if not spath.exists():
            self._commit()

    # ---- layout --------------------------------------------------------------------------
    @property
    def capacity(self) -> int:
        return min(a.shape[0] for a in self.arrays.values()) if self.arrays else 0

    @property
    def index_dir(self) -> Path:
        return self.dir / "index"

    def _create(self, obs_dim: int, action_dim: int) -> None:
        cols = {"ids": (2, np.int64), "maxes": (2, np.float64), "obs": (obs_dim, np.float32),
                "action": (action_dim, np.float32), "vector": (self.state.dim, np.float32)}
        for k, (d, dt) in cols.items():
            rows = max(8, CHUNK_BYTES // (np.dtype(dt).itemsize * d))
            self.arrays[k] = self.root.create_array(k, shape=(0, d), chunks=(rows, d), dtype=dt,
                                                    compressors=[Crc32cCodec()], fill_value=0, overwrite=True)
        self.state.obs_dim, self.state.action_dim = obs_dim, action_dim

    def _reserve(self, n: int) -> None:
        if n <= self.capacity:
            return
        cap = max(n, 2 * self.capacity, CHUNK * 16)
        cap = -(-cap // (CHUNK * 16)) * (CHUNK * 16)
        for a in self.arrays.values():
            a.resize((cap, *a.shape[1:]))

    # ---- integrity -----------------------------------------------------------------------
    def _check_chunks(self) -> None:
        """Every chunk holding committed rows must exist: a missing one would read as zeros."""
        n = self.state.n_pairs
        for k, a in self.arrays.items():
            rows = a.chunks[0]
            for i in range(-(-n // rows)):
                p = self.dir / "pairs.zarr" / k / "c" / str(i) / "0"
                if not p.is_file():
                    raise CorruptArtefact(f"{p}: chunk {i} of {k} (committed rows {i * rows}..) is missing")

    def index_digest(self) -> dict[str, str]:
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(self.index_dir.iterdir()) if p.is_file()}

    def check_index(self) -> None:
        """The index snapshot must hash to what the last commit recorded -- unless a crash hit a
        snapshot in progress (its ``store_version`` is newer than the commit; see LiveScorer._load)."""
        want = self.state.index_digest
        if not want:
            return
        manifest = self.index_dir / "index.json"
        try:
            version = json.loads(manifest.read_text())["meta"].get("store_version", 0)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise CorruptArtefact(f"{manifest}: unreadable index manifest ({e})") from e
        if version != self.state.maxes_version:
            return
        got = self.index_digest()
        for name, digest in want.items():
            if got.get(name) != digest:
                raise CorruptArtefact(f"{self.index_dir / name}: index snapshot file is missing or corrupt "
                                      "(checksum differs from the store's last commit)")

    # ---- reads ---------------------------------------------------------------------------
    def read_all(self) -> dict[str, np.ndarray]:
        """Committed rows of every array (empty arrays before the first pair). A chunk that fails its
        checksum or cannot be decoded raises :class:`CorruptArtefact` naming the array."""
        n = self.state.n_pairs
        if not self.arrays:
            return {}
        out = {}
        for k, a in self.arrays.items():
            try:
                out[k] = np.asarray(a[:n])
            except Exception as e:  # noqa: BLE001 -- crc mismatch, truncated chunk, ...
                raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k}: corrupt chunk data ({type(e).__name__}: {e})") from e
        return out

    # ---- writes --------------------------------------------------------------------------
    def append(self, rows: dict[str, np.ndarray], new_trajectories: list[str] = ()) -> None:
        """Write one micro-batch and commit it (the caller acks only after this returns)."""
        b = len(rows["ids"])
        if not self.arrays:
            self._create(rows["obs"].shape[1], rows["action"].shape[1])
        lo = self.state.n_pairs
        self._reserve(lo + b)
        _write_rows(self.arrays, lo, rows)
        self.state.n_pairs = lo + b
        self.state.trajectories.extend(new_trajectories)
        self._commit()

    def rewrite_maxes(self, pos_max: np.ndarray, neg_max: np.ndarray) -> None:
        n = self.state.n_pairs
        if len(pos_max) != n or len(neg_max) != n:
            raise InvalidInput(f"{len(pos_max)} maxes for {n} stored pairs")
        if n:
            self.arrays["maxes"][:n] = np.stack([pos_max, neg_max], axis=1)

    def mark_finished(self, trajectory_id: str) -> None:
        if trajectory_id not in self.state.finished:
            self.state.finished.append(trajectory_id)
            self._commit()

    def commit(self) -> None:
        self._commit()

    def _commit(self) -> None:
        path = self.dir / STATE
        tmp = path.with_name(f".{STATE}.tmp")
        d = {"format": self.format, **self.state.__dict__}
        tmp.write_text(json.dumps(d))
        os.replace(tmp, path)


def _write_rows(arrays: dict, lo: int, rows: dict[str, np.ndarray]) -> None:
    """Write ``rows[k]`` at ``[lo, lo+b)`` of every array: concurrently on zarr's event loop when its
    async API is reachable (each sync zarr write costs ~1 ms of overhead), else one by one."""
    b = len(next(iter(rows.values())))
    try:
        import asyncio

        from zarr.core.sync import sync

        async def _all() -> None:
            await asyncio.gather(*(a._async_array.setitem(slice(lo, lo + b), rows[k]) for k, a in arrays.items()))

        sync(_all())
    except (ImportError, AttributeError):
        for k, a in arrays.items():
            a[lo:lo + b] = rows[k]
