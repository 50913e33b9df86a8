"""The pair store's zarr arrays (a mixin of :class:`~qoq.server.store.PairStore`): their layout and chunking,
creating them all or none, growing them, the checks that every committed chunk exists and decodes, and reading
the committed rows back block by block. The log, the folds and the commit mark are server/store.py's."""
from __future__ import annotations

import math
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np
from zarr.codecs import Crc32cCodec

from qoq.indexer.errors import CorruptArtefact

from .storedir import STATE
from .storestate import FORMAT
from .wal import COLUMNS, segments

if TYPE_CHECKING:
    from .storestate import StoreState

# Before /3, zarr skipped chunks equal to the fill value: an obs or action chunk of zeros may be absent
# (the other columns are never all zero: unit vectors, increasing steps, maxes).
_MAY_BE_SKIPPED = ("obs", "action")
CHUNK = 256          # growth quantum is CHUNK * 16 rows
CHUNK_BYTES = 1 << 20  # new stores: folds write whole chunks (existing stores keep theirs)
BLOCK_BYTES = 64 << 20  # rows read back per block (a start; --vectors disk's rescorings)
# Every chunk is written, also one that equals the fill value (zarr skips those by default): the open
# check requires each chunk under the commit mark to exist (e.g. 4,096 zero actions of a station
# holding still), and skipping costs a compare against a fill-value chunk on every write.
_ARRAY_CONFIG = {"write_empty_chunks": True}


class PairColumns:
    """The arrays' part of the store; ``arrays``, ``root``, ``dir``, ``state`` and ``format`` are the store's."""

    arrays: dict[str, Any]
    root: Any
    dir: Path
    state: "StoreState"
    format: str

    @property
    def capacity(self) -> int:
        return min(a.shape[0] for a in self.arrays.values()) if self.arrays else 0

    def _create(self, obs_dim: int, action_dim: int) -> None:
        """The five arrays, all or none (a disk that filled at the third left two, and every later pair
        failed INTERNAL until a restart)."""
        cols = {"ids": (2, np.int64), "maxes": (2, np.float64), "obs": (obs_dim, np.float32),
                "action": (action_dim, np.float32), "vector": (self.state.dim, np.float32)}
        made = {}
        for k, (d, dt) in cols.items():
            rows = min(CHUNK * 16, max(8, CHUNK_BYTES // (np.dtype(dt).itemsize * d)))
            made[k] = self.root.create_array(k, shape=(0, d), chunks=(rows, d), dtype=dt,
                                             compressors=[Crc32cCodec()], fill_value=0, overwrite=True,
                                             config=_ARRAY_CONFIG)
        self.arrays = made
        self.state.obs_dim, self.state.action_dim = obs_dim, action_dim

    def _refuse_uncommitted_rows(self) -> None:
        """Rows in an array of a store whose ``state.json`` names no arrays, and no log to replay them from:
        rows are only folded after the first commit, so its commit mark was lost (deleted, a partial copy);
        opening it as a new store replaced every array at the first pair (every acknowledged pair gone,
        no error). (With log segments, a crash inside the replay's first fold is told apart by the log:
        records from row 0 write the rows again, later ones are refused as not continuing the store.)"""
        if segments(self.dir):
            return
        for k in COLUMNS:
            try:
                rows = self.root[k].shape[0]
            except Exception:  # noqa: BLE001 -- absent (or unreadable: replaced, as before)
                continue
            if rows:
                raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k} holds {rows} rows but {self.dir / STATE} "
                                      "names no stored pairs (it is missing or was replaced): the store's commit "
                                      f"mark is lost; restore {STATE} from a backup, or move the folder aside and "
                                      "start a new --store")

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
                if p.is_file():
                    continue
                if self.format == FORMAT or k not in _MAY_BE_SKIPPED:
                    raise CorruptArtefact(f"{p}: chunk {i} of {k} (committed rows {i * rows}..) is missing")
                a[i * rows:(i + 1) * rows] = 0  # what zarr skipped, written: from here on every chunk is checked

    # ---- reads ---------------------------------------------------------------------------
    def read_blocks(self, block_bytes: int = BLOCK_BYTES) -> Iterator[dict[str, np.ndarray]]:
        """The committed rows of every array, in blocks of rows of about ``block_bytes`` (the widest array's
        share), so that a caller keeping one column needs no second copy of it (a server's start read every
        column whole, then copied the vectors: twice their size at the peak; none before the first pair). A chunk
        that fails its checksum or cannot be decoded raises :class:`CorruptArtefact` naming the array."""
        n = self.state.n_pairs
        if not self.arrays or not n:
            return
        wide = max(self.arrays.values(), key=lambda a: a.dtype.itemsize * math.prod(a.shape[1:]))
        chunk = int(wide.chunks[0])  # (blocks of its whole chunks: each decoded once)
        step = max(1, block_bytes // (wide.dtype.itemsize * math.prod(wide.shape[1:]))) // chunk * chunk or chunk
        for lo in range(0, n, step):
            out = {}
            for k, a in self.arrays.items():
                try:
                    out[k] = np.asarray(a[lo:min(n, lo + step)])
                except Exception as e:  # noqa: BLE001 -- crc mismatch, truncated chunk, ...
                    raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k}: corrupt chunk data ({type(e).__name__}: "
                                          f"{e})") from e
            yield out

    def read_vector_blocks(self, n: int, block_bytes: int = BLOCK_BYTES) -> Iterator[tuple[int, np.ndarray]]:
        """``(first row, vectors)`` of rows ``[0, n)`` of the vector column alone, in blocks of whole chunks of
        about ``block_bytes`` (``qoq serve --vectors disk`` rescores from them: nothing of them in memory)."""
        a = self.arrays.get("vector") if self.arrays else None
        if a is None or not n:
            return
        chunk = int(a.chunks[0])
        step = max(1, block_bytes // (a.dtype.itemsize * math.prod(a.shape[1:]))) // chunk * chunk or chunk
        for lo in range(0, n, step):
            yield lo, self._read_vector(lambda: a[lo:min(n, lo + step)])

    def read_vector_rows(self, rows: np.ndarray) -> np.ndarray:
        """The vectors of the given rows (ascending, all folded), as ``[len(rows), dim]``."""
        a = self.arrays["vector"]
        return self._read_vector(lambda: a.get_orthogonal_selection((np.asarray(rows, np.int64), slice(None))))

    def _read_vector(self, read) -> np.ndarray:
        try:
            return np.asarray(read(), np.float32)
        except DECODE_ERRORS as e:  # a crc mismatch, a truncated chunk (an OSError, e.g. EIO, stays what it is)
            raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / 'vector'}: corrupt chunk data ({type(e).__name__}: "
                                  f"{e})") from e


DECODE_ERRORS = (ValueError, RuntimeError)  # what zarr's codecs raise for a chunk they cannot decode (a crc mismatch)


@contextmanager
def _chunks_of(array_dir: Path) -> Iterator[None]:
    """A chunk of ``array_dir`` that cannot be decoded, met reading or rewriting it (the partly filled last
    chunk is read back to be written): :class:`CorruptArtefact` naming the array (DATA_LOSS to a caller),
    not zarr's ValueError (INTERNAL; a traceback at start-up)."""
    try:
        yield
    except DECODE_ERRORS as e:
        raise CorruptArtefact(f"{array_dir}: corrupt chunk data ({type(e).__name__}: {e})") from e


def _write_rows(arrays: dict, lo: int, rows: dict[str, np.ndarray], where: Path) -> None:
    """Write ``rows[k]`` at ``[lo, lo+b)`` of every array (under ``where``): concurrently on zarr's event loop
    when its async API is reachable (each sync zarr write costs ~1 ms of overhead), else one by one."""
    b = len(next(iter(rows.values())))
    try:
        import asyncio

        from zarr.core.sync import sync

        async def _all() -> list:
            return await asyncio.gather(*(a._async_array.setitem(slice(lo, lo + b), rows[k]) for k, a in arrays.items()),
                                        return_exceptions=True)

        results = sync(_all())
    except (ImportError, AttributeError):
        for k, a in arrays.items():
            with _chunks_of(where / k):
                a[lo:lo + b] = rows[k]
        return
    for k, r in zip(arrays, results):
        if isinstance(r, BaseException):
            with _chunks_of(where / k):
                raise r
