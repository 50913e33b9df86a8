"""Output folders the harness commands own: each writes a marker file into its ``--out`` first, and writes
only into a folder that is absent, empty, marked by it, or recognised as its own from before the marker."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Callable, Iterator

from qoq.indexer.errors import InvalidInput
from qoq.indexer.files import write_json_atomic


def check_own_folder(out: Path, marker: str, command: str, earlier: Callable[[Path], bool], hint: str = "") -> None:
    """Refuse a file, or a non-empty folder without ``marker`` that ``earlier`` does not recognise."""
    if out.exists() and not out.is_dir():
        raise InvalidInput(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / marker).is_file() and not earlier(out):
        raise InvalidInput(f"--out {out} is a folder {command} did not write (no {marker}): refusing to write into "
                           f"it; pass a new or empty folder{hint}")


def mark_folder(out: Path, marker: str, fmt: str, **extra: object) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / marker, {"format": fmt, "version": 1, **extra})


LOCK = ".qoq.lock"  # held while a command writes the folder (its pid inside)


@contextlib.contextmanager
def hold_folder(out: Path, flag: str = "--out") -> Iterator[None]:
    """An exclusive flock on ``out/.qoq.lock`` (``out`` a folder) while a command writes it: a second run into the same
    folder is refused, naming the first's pid (two runs at once interleaved their files, the last writer's
    results.json beside the first's plots). The lock goes with the process, kill -9 included."""
    try:
        import fcntl
    except ImportError:  # (no flock here: nothing to hold)
        yield
        return
    fd, held = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644), False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = os.read(fd, 32).decode(errors="replace").strip()
            raise InvalidInput(f"{flag} {out} is being written by another qoq eval run{f' (pid {pid})' if pid else ''}: "
                               "wait for it to end, or use another folder") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        held = True
        yield
    finally:
        if held:  # (the pid of a run that ended stayed in the file, read as a run still writing)
            try:
                os.ftruncate(fd, 0)
            except OSError:
                pass
        os.close(fd)
