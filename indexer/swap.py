"""Folders replaced whole (a zarr store, an index snapshot): a writer fills a locked temporary sibling
(:func:`temp_dir`) and renames it into place (:func:`swap_in`), so a kill at any point leaves the old folder or
the new one whole (:func:`recover_swap`), and the temporary folder of a writer that died is removed by the next
writer (:func:`remove_stale`) -- never one a live writer holds. Without ``fcntl`` (Windows) temp folders are
neither locked nor cleaned."""
from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

try:
    import fcntl
except ImportError:  # (not Unix)
    fcntl = None

_HELD: dict[Path, tuple[int, Path, tuple[int, int]]] = {}  # temp folder -> (lock fd, lock file, folder's dev+inode)


def aside_of(path: Path) -> Path:
    """Where :func:`swap_in` moves the folder it replaces while the new one is renamed into place."""
    return path.with_name(f".{path.name}.old")


def swap_in(tmp: Path, path: Path) -> None:
    """Rename the folder ``tmp`` onto ``path``: an existing ``path`` is renamed aside (:func:`aside_of`) first
    and deleted once ``tmp`` is in, so a kill at any point leaves the old one or the new one whole (the old one
    aside when ``path`` is missing: :func:`recover_swap` moves it back). A reader's :func:`recover_swap` between
    the two renames (it took this writer for a dead one) puts the old one back: the swap is tried once more."""
    aside = aside_of(path)
    _check_held(tmp)
    _remove(_trash_of(aside))  # (a killed delete's)
    for _ in range(2):
        moved = path.exists() or path.is_symlink()
        if moved:
            _discard(aside)
            os.replace(path, aside)
        try:
            os.replace(tmp, path)
        except OSError as e:
            if e.errno not in (errno.ENOTEMPTY, errno.EEXIST) or not path.exists():
                raise
            continue  # (the old one is back in place, whole, as before the first rename)
        if moved:
            _discard(aside)
        return
    raise OSError(f"{path}: another process recovered it while this write was replacing it (twice); run it again")


def recover_swap(path: str | os.PathLike, is_whole: Callable[[Path], bool]) -> bool:
    """After a kill between :func:`swap_in`'s two renames ``path`` is missing and the folder it was replacing
    is beside it: move that back when ``is_whole`` says it is (True). Never fails a read: another reader
    moving it first, or a read-only mount, leaves the caller to find what is there."""
    path = Path(path)
    old = aside_of(path)
    try:
        found = not path.exists() and not path.is_symlink() and old.is_dir() and is_whole(old)
    except OSError:  # e.g. the aside name over NAME_MAX where the path's own name is not
        return False
    if found:
        try:
            os.replace(old, path)
        except OSError:
            return path.exists()
        return True
    return False


_ABANDONED: list[int] = []  # lock fds of interrupted writers' temp folders: held until the process exits


@contextmanager
def temp_dir(path: Path) -> Iterator[Path]:
    """A new folder ``.<name>.<random>`` beside ``path`` for a writer to fill and :func:`swap_in`, held by an
    flock on ``.<name>.<random>.lock`` while this writer lives (a kill -9 drops it); removed when the block
    ends (unless swapped in).
    Temp folders of dead writers of ``path`` are removed first (:func:`remove_stale`)."""
    remove_stale(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            yield tmp
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return
    while True:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".lock", dir=path.parent)
        lock = Path(name)
        tmp = lock.with_name(lock.name[:-len(".lock")])
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # (a cleaner holds a lock without its folder for a moment only)
            if _same_file(fd, lock):  # (else a cleaner took it for a dead writer's and unlinked it)
                tmp.mkdir()
                break
        except BaseException as e:
            if _same_file(fd, lock):
                lock.unlink(missing_ok=True)
            os.close(fd)
            if isinstance(e, FileExistsError):  # (an older QoQ's temp folder of that name): another name
                continue
            raise
        os.close(fd)
    st = tmp.stat()
    _HELD[tmp] = (fd, lock, (st.st_dev, st.st_ino))
    interrupted = False
    try:
        yield tmp
    except BaseException as e:
        interrupted = not isinstance(e, Exception)
        raise
    finally:
        _HELD.pop(tmp, None)
        for wait in (0.0, 0.05, 0.1, 0.2):  # (gone once swapped in; else a failed write's)
            time.sleep(wait)
            shutil.rmtree(tmp, ignore_errors=True)
            if not tmp.exists():
                break
        # Interrupted (Ctrl-C, SIGTERM), another thread may go on writing into it -- zarr's event loop, whose
        # wait the interrupt ended, makes the folder again for its next chunk -- so its lock stays, held (the fd
        # open) until this process is gone: then a later writer's remove_stale takes folder and lock
        if interrupted and not _is(path, st):  # (swapped in: its filling was over, no thread writes there)
            _ABANDONED.append(fd)
        else:
            if not tmp.exists() and _same_file(fd, lock):
                lock.unlink(missing_ok=True)
            os.close(fd)


def _is(path: Path, st: os.stat_result) -> bool:
    try:
        now = os.lstat(path)
    except OSError:
        return False
    return (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino)


def _check_held(tmp: Path) -> None:
    """Before a :func:`temp_dir` folder is swapped in: it and its lock are still the ones made for it. Where
    flock does not exclude other processes (some network file systems), a cleaner may have taken it for a
    dead writer's: a folder filled again by the writer would be partial, so nothing is replaced."""
    held = _HELD.get(tmp)
    if held is None:
        return
    fd, lock, ident = held
    try:
        st = tmp.lstat()
        same = (st.st_dev, st.st_ino) == ident and _same_file(fd, lock)
    except OSError:
        same = False
    if not same:
        raise OSError(f"{tmp}: another process removed this write's temporary folder while it was being filled "
                      "(its file system's locks are not shared between processes: NFS?); nothing was replaced, "
                      "run it again")


def remove_stale(path: Path) -> None:
    """Remove the temp folders (and locks) of writers of ``path`` that died: those whose lock no process holds.
    A folder without a lock file is never touched (it is not :func:`temp_dir`'s). Never fails."""
    if fcntl is None:
        return
    name = re.compile(re.escape(f".{path.name}.") + r"[a-z0-9_]{8}")  # (tempfile's names)
    try:
        locks = [e.name[:-len(".lock")] for e in os.scandir(path.parent) if e.name.endswith(".lock")]
    except OSError:
        return
    for base in sorted(b for b in locks if name.fullmatch(b)):
        folder, lock = path.parent / base, path.parent / f"{base}.lock"
        fd = _try_lock(lock)  # (None: held by a live writer)
        if fd is not None:
            if folder.is_dir() and not folder.is_symlink():
                shutil.rmtree(folder, ignore_errors=True)
            try:
                lock.unlink(missing_ok=True)
            except OSError:
                pass
            os.close(fd)


def _discard(p: Path) -> None:
    """Delete a replaced folder without ever leaving part of it where :func:`recover_swap` looks: it is renamed to
    ``<name>.deleting`` first (a kill during an rmtree in place left a partial old store there, moved back as whole
    once the new one was gone). A trash folder a killed delete left is removed first."""
    trash = _trash_of(p)
    _remove(trash)
    if not (p.exists() or p.is_symlink()):
        return
    try:
        os.replace(p, trash)
    except OSError:
        _remove(p)
        return
    _remove(trash)


def _trash_of(p: Path) -> Path:
    return p.with_name(p.name + ".deleting")


def _remove(p: Path) -> None:
    """Delete a folder, or a symlink in its place (rmtree refuses one: a symlinked store moved aside stayed)."""
    if p.is_symlink():
        p.unlink(missing_ok=True)
    else:
        shutil.rmtree(p, ignore_errors=True)


def _same_file(fd: int, path: Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _try_lock(path: Path) -> int | None:
    """The descriptor of ``path`` flocked without waiting; None when another process holds it (or it is gone)."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        if _same_file(fd, path):
            return fd
    except OSError:
        pass
    os.close(fd)
    return None
