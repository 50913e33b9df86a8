"""The durable pair store: every acknowledged pair of every station, in a zarr group.

Layout of ``STORE/``::

    pairs.zarr/  ids int64 [cap, 2]      (trajectory code = position in state.json's list, step)
                 obs f32 [cap, D]   action f32 [cap, A]   vector f32 [cap, dim]
                 maxes f64 [cap, 2]    (pos max, neg max; -inf without a negative set)
    state.json   format, config hash, dims, n_pairs (the commit mark), trajectory ids, finished and discarded ids,
                 and the sha256 of all that (an edit or damage that leaves valid JSON fails the open)
    (format /2: every chunk ends in a crc32c checksum; a bad chunk fails the open with the array named;
    /3: every chunk under the commit mark exists, also one of zeros -- a missing one fails the open)
    index/       snapshot of the live validation index (ValidationIndex.save: temp dir + rename)
    wal.<seq>.log  write-ahead log: one checksummed binary record per micro-batch not yet folded

A micro-batch is made durable by *one* buffered write of a compact record to the write-ahead log
(server/wal.py: header, new trajectory ids, the five columns' raw bytes, crc32) -- the caller
acknowledges its pairs only after :meth:`PairStore.append` returns, so an acknowledged pair
survives kill -9 (the kernel holds the written bytes; like the zarr path, no fsync). A background
thread *folds* the log into the zarr arrays every ``fold_interval`` seconds (rows ``[n, n+b)``,
then ``state.json`` replaced atomically: temp file + rename, then the folded log segments are
deleted); explicit commits (finish, validation snapshots, close) fold first. Opening a store
replays and folds whatever log survived a crash: records already folded (crash between the commit
and the segment deletion) are skipped, a torn last record (never acknowledged) is dropped, a bad
checksum anywhere else is :class:`CorruptArtefact`. Rows past the commit mark are ignored on open.
"""
from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from qoq.indexer.errors import CorruptArtefact, InvalidInput
from qoq.indexer.files import fsync_dir, write_json_atomic

from . import activity, columns
from .activity import ActivityWriter
from .columns import _ARRAY_CONFIG, PairColumns, _chunks_of, _write_rows
from .exceptions import StoreGone
from .fdio import write_all
from .storedir import STATE, lock_store, refuse_foreign, sweep_partial_writes
from .storestate import CHECKSUM, FORMAT, StoreState, check_index, index_digest, read_state, state_checksum
from .wal import COLUMNS, decode_records, encode_record, segments

FOLD_INTERVAL = 0.5   # seconds between background folds of the log into zarr


class PairStore(PairColumns):
    """Append-only (plus in-place max rewrites) zarr store with an atomic commit mark, fronted by a
    write-ahead log. ``state`` is the logical state (every appended row); ``state.json`` holds the
    folded part. Writers (append, rewrite_maxes, mark_finished, commit) must be serialised by the
    caller (the server core's lock); the background folder synchronises with them internally."""

    def __init__(self, directory: str | os.PathLike, config_hash: str, dim: int,
                 fold_interval: float | None = FOLD_INTERVAL, fsync: bool = False) -> None:
        """``fsync=True`` flushes every log record to disk before it is acknowledged: durable against
        power loss too, at the cost of one fsync per micro-batch (default: safe against process crashes)."""
        self.fsync = fsync
        self.on_gone: Callable[[str], object] | None = None  # told once when the fold thread finds the store gone
        self.activity: ActivityWriter | None = None  # open trajectories' idle times, written beside (server/activity.py)

        self.dir = Path(directory).absolute()  # (a relative path broke after a chdir; absolute, not resolved:
        refuse_foreign(self.dir)                 #  a symlink swapped under the server is still noticed)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._lock_fd = lock_store(self.dir)  # before anything is read: another server may be replaying the log
        self._identity = self._identity_now()
        self._gone: str | None = None  # once seen gone, for good (see check_present)
        self._log_broken: str | None = None  # a torn record that could not be cut off the log (see append)
        try:
            self._open(config_hash, dim, fold_interval)
        except BaseException:
            os.close(self._lock_fd)
            raise

    def _open(self, config_hash: str, dim: int, fold_interval: float | None) -> None:
        import zarr

        spath = self.dir / STATE
        sweep_partial_writes(self.dir / "pairs.zarr")  # (a fold a kill cut short: zarr's temp files)
        self.format, self.state = read_state(spath, self.dir, config_hash, dim)
        self.idle_at_open = activity.read(self.dir)  # (each open trajectory's idle seconds when the last run stopped)
        try:
            self.root = zarr.open_group(str(self.dir / "pairs.zarr"), mode="a", zarr_format=3)
        except Exception as e:  # noqa: BLE001 -- any unreadable group metadata
            raise CorruptArtefact(f"{self.dir / 'pairs.zarr'}: unreadable zarr group ({e})") from e
        self.arrays: dict = {}
        if self.state.obs_dim is None:
            self._refuse_uncommitted_rows()  # (before the log replay and the first append replace them)
        else:
            for k in COLUMNS:
                try:
                    self.arrays[k] = self.root[k].with_config(_ARRAY_CONFIG)
                except KeyError:
                    raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k}: pair array is missing") from None
                except Exception as e:  # noqa: BLE001 -- corrupt zarr.json
                    raise CorruptArtefact(f"{self.dir / 'pairs.zarr' / k}: unreadable array metadata ({e})") from e
            cap = self.capacity
            if any(a.shape[0] < self.state.n_pairs for a in self.arrays.values()):
                raise CorruptArtefact(f"{self.dir}: arrays hold fewer rows ({cap}) than committed ({self.state.n_pairs})")
            self._check_chunks()
        upgraded, self.format = self.format != FORMAT, FORMAT  # an older store's skipped chunks are written now
        self._fold_lock = threading.RLock()   # zarr writes + state.json
        self._wal_lock = threading.Lock()     # the open log segment, the pending records
        self._pending: list[tuple[int, dict[str, np.ndarray], int, list[str]]] = []  # (lo, rows, code0, new ids)
        self._folded_n = self.state.n_pairs           # rows in zarr under the commit mark
        self._folded_traj = len(self.state.trajectories)
        self._meta = self._meta_of(self.state)        # committed finished / index version (see _commit)
        self._wal_fd, self._wal_path, self._sealed = None, None, []
        self._seq = self._last_seq() + 1
        self._replay()
        if upgraded or not spath.exists():
            self._commit()
        self._closed = threading.Event()
        self._folder = None
        if fold_interval:
            self._folder = threading.Thread(target=self._fold_loop, args=(fold_interval,), name="qoq-store-fold",
                                            daemon=True)
            self._folder.start()

    # ---- layout --------------------------------------------------------------------------
    @property
    def index_dir(self) -> Path:
        return self.dir / "index"

    def index_digest(self) -> dict[str, str]:
        return index_digest(self.index_dir)

    def check_index(self) -> None:
        """The index snapshot must hash to what the last commit recorded (see :func:`check_index`)."""
        check_index(self.index_dir, self.state)

    # ---- write-ahead log ---------------------------------------------------------------
    def _last_seq(self) -> int:
        segs = segments(self.dir)
        return segs[-1][0] if segs else 0

    def _replay(self) -> None:
        """Fold the log segments a crash left behind (see the module docstring), then delete them."""
        segs = segments(self.dir)
        if not segs:
            return
        st = self.state
        for i, (_, path) in enumerate(segs):
            data = path.read_bytes()
            for lo, rows, code0, ids in decode_records(data, path, self.state.dim, last=i == len(segs) - 1):
                b = len(rows["ids"])
                if lo + b <= st.n_pairs:  # folded before the crash
                    continue
                if lo != st.n_pairs:
                    raise CorruptArtefact(f"{path}: log record for rows {lo}..{lo + b} does not continue the "
                                          f"store ({st.n_pairs} rows): the store is corrupt")
                if code0 + len(ids) <= len(st.trajectories):
                    if st.trajectories[code0:code0 + len(ids)] != ids:
                        raise CorruptArtefact(f"{path}: log record names trajectories that differ from {STATE}")
                    ids = []
                elif code0 != len(st.trajectories):
                    raise CorruptArtefact(f"{path}: log record's trajectory codes do not continue {STATE}")
                if not self.arrays:
                    self._create(rows["obs"].shape[1], rows["action"].shape[1])
                elif rows["obs"].shape[1] != st.obs_dim or rows["action"].shape[1] != st.action_dim:
                    raise CorruptArtefact(f"{path}: log record dims differ from the store's")
                self._pending.append((lo, rows, code0, ids))
                st.n_pairs = lo + b
                st.add_trajectories(ids)  # (stations are not in the log: a take the crash caught before its fold)
        self._fold()
        if self.fsync:
            os.sync()
        for _, path in segs:
            path.unlink(missing_ok=True)

    def _open_segment(self) -> None:
        self._wal_path = self.dir / f"wal.{self._seq:08d}.log"
        self._seq += 1
        self._wal_fd = os.open(self._wal_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        if self.fsync:  # the segment's name must survive a power cut as its records do
            fsync_dir(self.dir)

    def _identity_now(self) -> tuple[int, ...]:
        d, lock = os.stat(self.dir), os.stat(self.dir / "lock")
        return d.st_dev, d.st_ino, lock.st_dev, lock.st_ino

    def check_present(self) -> None:
        """The folder and the lock this store was opened on are still there (two stats). An ``rm -rf``
        of the store while serving left the log segment an unlinked file that took every record, the
        server acknowledged pairs no restart could find, and zarr refilled a new folder with chunks
        alone; a lock file removed lets a second server open the store."""
        if self._gone is None:
            try:
                same = self._identity_now() == self._identity
            except (FileNotFoundError, NotADirectoryError):
                same = False  # (any other OSError, e.g. EIO, is raised as it is: it may pass)
            if not same:  # for good: a folder moved away and back may have missed a fold (the fold thread stopped)
                self._gone = (f"{self.dir}: the store's folder or its lock file was removed or replaced while the "
                              "server ran; nothing more is stored there. Stop this server; pairs it acknowledged "
                              "before are in the store, if the folder was moved rather than deleted")
        if self._gone is not None:
            raise StoreGone(self._gone)

    # ---- writes --------------------------------------------------------------------------
    def append(self, rows: dict[str, np.ndarray], new_trajectories: list[str] = (),
               stations: list[str] | None = None) -> None:
        """Make one micro-batch durable: one write of a log record (the caller acks only after this
        returns). The rows join the zarr arrays at the next fold. ``stations``: the new trajectories' (not in the
        log record: committed with the fold's state, best effort)."""
        b = len(rows["ids"])
        if not b:
            return
        self.check_present()
        if self._log_broken is not None:  # (the pending rows still fold: only the log takes no more)
            raise StoreGone(self._log_broken)
        st = self.state
        if not self.arrays:
            with self._fold_lock:
                self._create(rows["obs"].shape[1], rows["action"].shape[1])
                self._commit()
        rows = {k: np.ascontiguousarray(rows[k], dtype=self.arrays[k].dtype) for k in COLUMNS}
        ids = list(new_trajectories)
        lo, code0 = st.n_pairs, len(st.trajectories)
        rec = encode_record(lo, rows, code0, ids)
        with self._wal_lock:
            if self._wal_fd is None:
                self._open_segment()
            at = os.lseek(self._wal_fd, 0, os.SEEK_CUR)
            try:
                write_all(self._wal_fd, rec)
                if self.fsync:
                    os.fsync(self._wal_fd)
            except BaseException:  # e.g. disk full: cut the torn record so the log stays replayable
                try:
                    os.ftruncate(self._wal_fd, at)
                    os.lseek(self._wal_fd, at, os.SEEK_SET)
                except OSError as e:  # a record after the torn one would make the log unreadable: none is written
                    self._log_broken = (f"{self.dir}: a failed write-ahead log write could not be cut back ({e}); "
                                        "nothing more is stored. Restart the server: every pair it acknowledged is "
                                        "in the store")
                raise
            self._pending.append((lo, rows, code0, ids))
            st.n_pairs = lo + b
            st.add_trajectories(ids, stations)

    def add_trajectories(self, ids: list[str], stations: list[str] | None = None) -> None:
        """Known trajectory ids without rows, committed at once (``qoq store compact``: a discarded take keeps its
        id, which takes no pair again, and its code; its rows go). Rows appended later may name their codes."""
        with self._fold_lock:
            self._fold()
            if len(set(ids)) != len(ids) or set(ids) & set(self.state.trajectories):
                raise InvalidInput("trajectory ids repeat, or are known already")
            self.state.add_trajectories(ids, stations)
            self._folded_traj = len(self.state.trajectories)
            self._commit()

    def flush(self) -> None:
        """Fold the log into the zarr arrays and commit (durable either way; this bounds the log)."""
        with self._fold_lock:
            self._fold()

    def _fold(self) -> None:
        """Write pending records to zarr, replace state.json, delete the folded log segments.
        Holds ``_fold_lock``; appends go on meanwhile (into a fresh segment)."""
        with self._wal_lock:
            pending, self._pending = self._pending, []
            if self._wal_fd is not None:  # seal the segment: new appends go to a fresh one
                fd, self._wal_fd = self._wal_fd, None  # (first: a close that fails has freed the number anyway, and
                self._sealed.append(self._wal_path)    #  the next record went into whatever file took it next)
                self._wal_path = None
                try:
                    os.close(fd)
                except OSError as e:  # (NFS, FUSE: a failed write-back is told here) the rows are in memory:
                    logging.getLogger(__name__).error(  # this fold puts them in zarr, which makes them durable
                        "%s: closing a write-ahead log segment failed (%s): its records may not all be on disk; "
                        "they are folded into the store from memory now (a crash before that fold would lose "
                        "them: --fsync reports such failures before a pair is acknowledged)", self.dir, e)
            sealed = list(self._sealed)
        if not pending:
            return
        try:
            self.check_present()  # (zarr would make the folder again, with chunks alone)
            lo = pending[0][0]
            cat = {k: np.concatenate([r[k] for _, r, _, _ in pending]) if len(pending) > 1 else pending[0][1][k]
                   for k in COLUMNS}
            n = lo + len(cat["ids"])
            self._reserve(n)
            _write_rows(self.arrays, lo, cat, self.dir / "pairs.zarr")
            _, _, code0, ids = pending[-1]
            self._folded_n, self._folded_traj = n, max(self._folded_traj, code0 + len(ids))
            self._commit()
        except BaseException:
            with self._wal_lock:  # still in the log (and in memory): the next fold retries
                self._pending[:0] = pending
            raise
        if self.fsync:
            os.sync()  # the folded zarr chunks and state.json reach the disk before their log goes
        for path in sealed:
            path.unlink(missing_ok=True)
        with self._wal_lock:
            self._sealed = [p for p in self._sealed if p not in sealed]

    def _fold_loop(self, interval: float) -> None:
        import logging

        log, said = logging.getLogger(__name__), set()
        while not self._closed.wait(interval):
            try:
                if self._pending:
                    self.flush()
                else:
                    self.check_present()  # (also when idle: a folder moved away and back is noticed)
                if self.activity is not None:
                    self.activity.maybe_write(time.monotonic())  # (checks the folder just before it writes)
            except StoreGone as e:  # (for good: said once, not every interval)
                if self.on_gone is not None:  # (the scorer goes out of service, and says so)
                    self.on_gone(str(e))
                else:
                    log.critical("%s", e)
                return
            except OSError as e:  # (e.g. EACCES, ELOOP on the store's path: said once per errno, not every 0.5 s)
                if e.errno not in said:
                    said.add(e.errno)
                    log.error("the store %s: %s while %s (retried every %g s; said once)", self.dir, e,
                              "folding the write-ahead log" if self._pending else "checking that the store is there",
                              interval)
            except CorruptArtefact as e:  # (a damaged chunk: a traceback every 0.5 s told no more than this)
                if str(e) not in said:
                    said.add(str(e))
                    log.error("folding the write-ahead log failed: %s (the log keeps the rows; retried every %g s; "
                              "said once)", e, interval)
            except Exception:  # noqa: BLE001 -- the log keeps the rows; retried next time / at close
                log.exception("folding the write-ahead log failed")

    def read_rows(self, column: str, rows) -> np.ndarray:
        """Stored rows of one column (by row number), folding the log first when they are in it."""
        rows = np.asarray(rows, np.int64)
        if len(rows) and int(rows.max()) >= self._folded_n:
            self.flush()
        with _chunks_of(self.dir / "pairs.zarr" / column):
            return np.asarray(self.arrays[column].get_orthogonal_selection((rows, slice(None))))

    def rewrite_maxes(self, pos_max: np.ndarray, neg_max: np.ndarray) -> None:
        n = self.state.n_pairs
        if len(pos_max) != n or len(neg_max) != n:
            raise InvalidInput(f"{len(pos_max)} maxes for {n} stored pairs")
        with self._fold_lock:
            self._fold()
            if n:
                with _chunks_of(self.dir / "pairs.zarr" / "maxes"):
                    self.arrays["maxes"][:n] = np.stack([pos_max, neg_max], axis=1)

    def mark_finished(self, trajectory_id: str) -> None:
        self._commit_added(self.state.finished, trajectory_id)

    def mark_discarded(self, trajectory_id: str) -> None:
        self._commit_added(self.state.discarded, trajectory_id)

    def _commit_added(self, ids: list[str], trajectory_id: str) -> None:
        """Add an id to a committed list: it stays in memory only once committed. (A commit that failed
        -- a full disk -- left it in the list, so the retry skipped the commit and acknowledged a finish
        or discard that no restart found.)"""
        with self._fold_lock:
            if trajectory_id in ids:
                return
            ids.append(trajectory_id)
            try:
                self.commit()
            except BaseException:
                ids.remove(trajectory_id)
                self._meta = self._meta_of(self.state)  # (a later background fold must not publish it either)
                raise

    def commit(self) -> None:
        """Fold the log, then commit the logical state (finished ids, index version) to state.json."""
        self.check_present()
        with self._fold_lock:
            self._fold()
            self._meta = self._meta_of(self.state)
            self._commit()
            if self.fsync:  # (a fold with records syncs; a commit of metadata alone -- finished, validation -- too)
                os.sync()

    def vector_blocks(self, block_bytes: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Every stored row's vector, read back from zarr block by block: the log is folded first, so a caller
        that holds off appends (the scorer's lock) reads every row. A fold that fails raises before any block."""
        n = self.folded_for_reading()
        return self.read_vector_blocks(n, block_bytes or columns.BLOCK_BYTES)

    def vector_rows(self, rows) -> np.ndarray:
        self.folded_for_reading()
        return self.read_vector_rows(np.asarray(rows, np.int64))

    def folded_for_reading(self) -> int:
        """Fold the log into zarr now (what a read of the vectors needs) and return the rows folded."""
        self.check_present()
        with self._fold_lock:
            self._fold()
            return self._folded_n

    def close(self) -> None:
        """Stop the background folder, fold what is left, release the store's lock."""
        self._closed.set()
        if self._folder is not None:
            self._folder.join(timeout=30)
        try:
            self.flush()
            if self.activity is not None and self._gone is None:
                try:
                    self.activity.maybe_write(time.monotonic(), force=True)  # (checks the folder just before)
                except (StoreGone, OSError):  # (gone: said by whoever found it; idle times count from the next start)
                    pass
        finally:
            if self._lock_fd is not None:
                os.close(self._lock_fd)  # (the lock goes with the descriptor)
                self._lock_fd = None

    @staticmethod
    def _meta_of(st: StoreState) -> dict:
        return {"finished": list(st.finished), "discarded": list(st.discarded), "maxes_version": st.maxes_version,
                "index_digest": dict(st.index_digest)}

    def _commit(self) -> None:
        """state.json := the folded rows + the last explicitly committed metadata (so a background
        fold never publishes a half-done validation snapshot)."""
        d = {"format": self.format, **self.state.__dict__, **self._meta, "n_pairs": self._folded_n,
             "trajectories": self.state.trajectories[: self._folded_traj]}
        stations = self.state.stations[: self._folded_traj]
        d.pop("stations")
        if any(stations):  # (absent while none is known: such a store still opens in a QoQ from before them)
            d["stations"] = stations
        write_json_atomic(self.dir / STATE, {**d, CHECKSUM: state_checksum(d)}, fsync=False, indent=None)  # --fsync: os.sync() after the fold
