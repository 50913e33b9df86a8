"""What a pair store holds, read without opening it (``qoq store info``): also while a server serves it, which
this takes no lock from and writes nothing for. Counts are those of its last commit (``state.json``): pairs
still in the write-ahead log (a server running, or one that stopped uncleanly) are not in them."""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from qoq.indexer.errors import CorruptArtefact
from qoq.indexer.snapshot import read_set_counts

from .fdio import held_by
from .storedir import STATE
from .storestate import read_state, recorded_identity
from .wal import COLUMNS


@dataclass(frozen=True)
class StoreInfo:
    path: str
    format: str
    config_hash: str
    dim: int
    obs_dim: int | None
    action_dim: int | None
    pairs: int
    trajectories: int           # with stored pairs, discarded ones aside
    finished: int
    open: int                   # with stored pairs, neither finished nor discarded
    discarded: int              # discarded takes (with rows or, after a compaction, without)
    discarded_pairs: int        # their rows still stored: what ``qoq store compact`` drops
    freed_bytes: int            # about what it frees: the columns' whole chunks those rows' going empties
    validation: dict[str, int] | None  # trajectories per set of its validation snapshot (None: none readable now)
    bytes: dict[str, int] = field(default_factory=dict)  # per part of the folder
    log_bytes: int = 0          # write-ahead log segments: pairs not yet folded into the counts
    served_by: str | None = None  # the pid holding the store's lock ('' unknown), None: no server

    def to_dict(self) -> dict:
        return asdict(self)


def store_info(store_dir: str | os.PathLike) -> StoreInfo:
    d = Path(store_dir).absolute()
    config_hash, dim = recorded_identity(d)
    fmt, st = read_state(d / STATE, d, config_hash, dim)  # (its checksum, format, pair count)
    rows_of = np.zeros(len(st.trajectories), np.int64)
    if st.n_pairs:
        rows_of = np.bincount(_codes(d, st.n_pairs), minlength=len(st.trajectories))
    if len(rows_of) > len(st.trajectories):
        raise CorruptArtefact(f"{d / 'pairs.zarr' / 'ids'}: rows name trajectory codes past the store's "
                              f"{len(st.trajectories)} trajectories: the store is corrupt")
    discarded, finished = set(st.discarded), set(st.finished)
    gone = np.array([t in discarded for t in st.trajectories], bool)
    done = np.array([t in finished for t in st.trajectories], bool)
    stored = rows_of > 0
    counts = read_set_counts(d / "index")  # (the manifest alone: no FAISS file read, nothing recovered or written)
    validation = None if counts is None else {w: c["trajectories"] for w, c in counts.items()}
    parts, log = _sizes(d)
    dropped = int(rows_of[gone].sum())
    freed = sum(_freed(d / "pairs.zarr" / k, parts[k], st.n_pairs, st.n_pairs - dropped) for k in COLUMNS) \
        if dropped else 0
    return StoreInfo(str(d), fmt, config_hash, dim, st.obs_dim, st.action_dim, st.n_pairs,
                     int((stored & ~gone).sum()), int((stored & done & ~gone).sum()), int((stored & ~done & ~gone).sum()),
                     len(discarded), dropped, freed, validation, parts, log, held_by(d / "lock"))


def _sizes(d: Path) -> tuple[dict[str, int], int]:
    """Bytes per part of the store's folder (each column, index, contexts, other) and of its log segments, in one
    walk (a segment a serving server removed between two walks made "other" negative)."""
    parts = {**{k: 0 for k in COLUMNS}, "index": 0, "contexts": 0, "other": 0}
    log = 0
    for root, _dirs, files in os.walk(d):
        rel = Path(root).relative_to(d).parts
        part = (rel[1] if len(rel) > 1 and rel[0] == "pairs.zarr" and rel[1] in COLUMNS
                else rel[0] if rel and rel[0] in ("index", "contexts") else "other")
        for f in files:
            try:
                size = os.lstat(os.path.join(root, f)).st_size
            except FileNotFoundError:
                continue
            if not rel and f.startswith("wal.") and f.endswith(".log"):
                log += size
            else:
                parts[part] += size
    return parts, log


def _freed(array_dir: Path, size: int, before: int, after: int) -> int:
    """About the bytes of ``array_dir`` a copy of ``after`` of its ``before`` rows saves: its chunks of whole
    rows (each written whole, also one partly filled) of the ones it holds."""
    import zarr

    try:
        rows = int(zarr.open_array(str(array_dir), mode="r").chunks[0])
    except Exception:  # noqa: BLE001 -- an estimate: a damaged array is said by the server's start
        return 0
    held = -(-before // rows)
    return int(size * (1 - -(-after // rows) / held)) if held else 0


def _codes(d: Path, n: int) -> np.ndarray:
    import zarr

    path = d / "pairs.zarr" / "ids"
    try:
        codes = np.asarray(zarr.open_array(str(path), mode="r")[:n, 0], np.int64)
    except Exception as e:  # noqa: BLE001 -- missing or damaged array, a chunk failing its checksum
        raise CorruptArtefact(f"{path}: unreadable ({type(e).__name__}: {e})") from e
    if len(codes) != n or (n and codes.min() < 0):
        raise CorruptArtefact(f"{path}: holds fewer rows than committed, or bad trajectory codes")
    return codes
