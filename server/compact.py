"""Compacting a pair store (``qoq store compact``): a copy without the rows of its discarded trajectories.

``DiscardTrajectory`` only marks a take: its rows -- each pair's projected gradient (k x 4 bytes), observation,
action -- stay in the store for good, disk a long-running service never gets back. ``compact`` copies a store no
server holds into a new folder without them. Everything else comes along as it was: every other row and its
maxes, the trajectory list (a discarded id stays known, without rows, so it still takes no pair again), the
finished and discarded marks, the validation snapshot (as the copy's own), the open takes' contexts and idle
times. A server on the copy answers every ranking, score and trajectory as one on the original did, and goes on
recording the open takes. The copy is written into a temp folder beside ``--out`` (``.NAME.compacting``) and
renamed into place when whole: a kill leaves no half store at ``--out``, and the next compaction removes the
temp. The original is not changed, but for what a server's start does too (its crashed log folded in)."""
from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from qoq.indexer import live
from qoq.indexer.errors import CorruptArtefact, InvalidInput
from qoq.indexer.index import ValidationIndex
from qoq.indexer.snapshot import recorded_checkpoint

from qoq.indexer.files import fsync_dir

from . import activity
from .contexts import copy_files
from .exceptions import StoreInUse
from .fdio import HeldLock, lock_exclusive
from .store import PairStore
from .storedir import STATE, folder_bytes, inside_a_store, is_pair_store
from .storestate import recorded_identity

TEMP_SUFFIX = ".compacting"


@dataclass(frozen=True)
class Compacted:
    pairs_before: int
    pairs_after: int
    dropped_trajectories: int  # discarded takes whose rows went
    bytes_before: int
    bytes_after: int
    maxes_recomputed: bool     # the store's maxes were not its snapshot's (a crash inside a validation change)


def compact(store_dir: str | os.PathLike, out_dir: str | os.PathLike,
            progress: Callable[[int, int], object] | None = None) -> Compacted:
    """Copy the store at ``store_dir`` to ``out_dir`` (new, or an empty folder) without its discarded trajectories'
    rows. ``progress`` is told ``(rows read, the store's rows)`` after each block. StoreInUse while a server (or
    another compaction) holds the store."""
    src_dir, out = Path(store_dir).absolute(), Path(out_dir).absolute()
    config_hash, dim = recorded_identity(src_dir)
    _check_out(src_dir, out)
    tmp = out.parent / f".{out.name}{TEMP_SUFFIX}"
    _remove_dead_temp(tmp)
    src = PairStore(src_dir, config_hash, dim, fold_interval=None)
    try:  # (the original stays locked until the copy is in place: no server takes pairs the copy would lack)
        index, stale = _snapshot_of(src, config_hash)
        dst = PairStore(tmp, config_hash, dim, fold_interval=None)
        try:
            dropped = _copy(src, dst, index if stale else None, progress)
            if index is not None:
                _adopt_snapshot(src, dst, index, stale)
        except BaseException:
            dst.close()
            _remove_lock_last(tmp)
            raise
        dst.close()
        try:
            os.sync()  # (the copy on disk before it is named: the original may be removed once it is checked)
            os.rename(tmp, out)  # (onto a missing or empty folder)
            fsync_dir(out.parent)
        except BaseException:
            _remove_lock_last(tmp)
            raise
        before, after = src.state.n_pairs, dst.state.n_pairs
    finally:
        src.close()
    return Compacted(before, after, dropped, folder_bytes(src_dir), folder_bytes(out), stale)


def _check_out(src: Path, out: Path) -> None:
    real_src, real_out = src.resolve(), out.parent.resolve() / out.name  # (symlinks and .. followed: the folders
    if real_out == real_src or real_out.is_relative_to(real_src) or real_src.is_relative_to(real_out):  # themselves)
        raise InvalidInput(f"--out {out} is the store {src}, lies inside it or holds it: choose a new folder beside it")
    if not out.parent.is_dir():
        raise InvalidInput(f"--out {out}: its folder {out.parent} does not exist")
    holder = inside_a_store(out.parent)
    if holder is not None:
        raise InvalidInput(f"--out {out} lies inside the pair store {holder}: choose a folder outside any store")
    if out.is_symlink():
        raise InvalidInput(f"--out {out} is a symbolic link: name the folder itself (or a new one inside it)")
    if out.exists():
        if not out.is_dir() or any(out.iterdir()):
            raise InvalidInput(f"--out {out} exists and is not an empty folder: choose a new one (nothing is replaced)")
        if os.stat(out).st_dev != os.stat(out.parent).st_dev:  # (the copy is made beside it, then renamed onto it)
            raise InvalidInput(f"--out {out} is a mount point: name a new folder inside it ({out / 'store'})")


def _remove_dead_temp(tmp: Path) -> None:
    """The temp folder a killed compaction left (its lock free, or gone with the rest of it being removed),
    removed; one being written is refused, as is a folder of that name that is not a store's."""
    if not tmp.exists() and not tmp.is_symlink():
        return
    if not tmp.is_dir() or tmp.is_symlink() or not is_pair_store(tmp):
        raise InvalidInput(f"{tmp} is in the way of the compacted store and is not one a compaction left; move it")
    if (tmp / "lock").exists():
        try:
            os.close(lock_exclusive(tmp / "lock"))
        except HeldLock as e:
            raise StoreInUse(f"{tmp}: another compaction is writing it{f' (pid {e.pid})' if e.pid else ''}") from None
    _remove_lock_last(tmp)


def _remove_lock_last(tmp: Path) -> None:
    """Remove a temp store, its state.json and then its lock file last: a kill midway leaves a temp that still
    reads as a store's (whatever of its index or arrays is left), which the next compaction removes."""
    if not tmp.is_dir():
        return
    for p in tmp.iterdir():
        if p.name not in (STATE, "lock"):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
    (tmp / STATE).unlink(missing_ok=True)
    (tmp / "lock").unlink(missing_ok=True)
    tmp.rmdir()


def _snapshot_of(src: PairStore, config_hash: str) -> tuple[ValidationIndex | None, bool]:
    """The store's validation snapshot (checked against its last commit, as a server's start checks it) and
    whether the stored maxes are not its (a crash between the snapshot and the maxes' rewrite)."""
    ValidationIndex.recover(src.index_dir)  # (a crash between a snapshot's two renames)
    if not src.index_dir.exists():
        if src.state.n_pairs or src.state.maxes_version:
            raise CorruptArtefact(f"{src.index_dir}: the store's validation index snapshot is missing "
                                  f"({src.state.n_pairs} stored pairs depend on it)")
        return None, False
    src.check_index()
    index = ValidationIndex.load(src.index_dir, expect_hash=config_hash)
    return index, index.meta.get("store_version", 0) != src.state.maxes_version


def _copy(src: PairStore, dst: PairStore, recompute_with: ValidationIndex | None,
          progress: Callable[[int, int], object] | None) -> int:
    """Every row of a trajectory not discarded, in order, with the whole trajectory list (codes unchanged), the
    marks, contexts and idle times. Returns how many discarded trajectories had rows."""
    st = src.state
    discarded = set(st.discarded)
    out = np.array([tid in discarded for tid in st.trajectories], bool)
    dst.add_trajectories(list(st.trajectories), list(st.stations))
    had_rows = np.zeros(len(out), bool)
    for block in src.read_blocks():
        codes = block["ids"][:, 0]
        if len(codes) and (codes.min() < 0 or codes.max() >= len(out)):
            raise CorruptArtefact(f"{src.dir / 'pairs.zarr' / 'ids'}: a row names trajectory code {int(codes.max())}, "
                                  f"the store knows {len(out)}: the store is corrupt")
        had_rows[codes] = True
        keep = ~out[codes]
        rows = {k: v[keep] for k, v in block.items()}
        if recompute_with is not None and len(rows["ids"]):
            rows["maxes"] = np.stack(live.recompute(rows["vector"], recompute_with), 1)
        dst.append(rows)
        dst.flush()  # (the log holds one block at a time)
        if progress is not None:
            progress(len(codes), st.n_pairs)
    dst.state.finished, dst.state.discarded = list(st.finished), list(st.discarded)
    dst.commit()
    copy_files(src.dir, dst.dir, [t for t in st.trajectories if t not in discarded])
    finished = set(st.finished)
    idle = {t: v for t, v in activity.read(src.dir).items() if t not in discarded and t not in finished}
    if idle:
        activity.write(dst.dir, idle)
    return int((had_rows & out).sum())


def _adopt_snapshot(src: PairStore, dst: PairStore, index: ValidationIndex, stale: bool) -> None:
    """The validation snapshot, as the copy's own (its store id), committed with the copy's maxes: a server on the
    copy trusts them as it trusts the original's. The version stays the original's (its page tokens hold on the
    copy: the same scores), past it when the maxes were computed again."""
    version = max(src.state.maxes_version, index.meta.get("store_version", 0)) + 1 if stale else src.state.maxes_version
    index.meta["store_version"], index.meta["store_id"] = version, dst.state.store_id
    if index.meta.get("checkpoint"):  # (where it is now, when the original's was copied with its project)
        index.meta["checkpoint"] = recorded_checkpoint(src.index_dir, index.meta)
    index.save(dst.index_dir)
    dst.state.maxes_version, dst.state.index_digest = version, dst.index_digest()
    dst.commit()
