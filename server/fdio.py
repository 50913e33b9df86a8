"""Whole reads and writes on raw file descriptors (the write-ahead log, the featurizer child's pipes):
``os.read`` / ``os.write`` may move fewer bytes than asked."""
from __future__ import annotations

import os


def write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def read_exact(fd: int, n: int) -> bytes | None:
    """``n`` bytes, or None at end of file (also after a partial read)."""
    chunks, got = [], 0
    while got < n:
        b = os.read(fd, min(n - got, 1 << 22))
        if not b:
            return None
        chunks.append(b)
        got += len(b)
    return b"".join(chunks) if len(chunks) != 1 else chunks[0]


class HeldLock(OSError):
    """The lock is held by another process (``pid``: what it wrote into the lock file, may be empty)."""

    def __init__(self, path: str | os.PathLike, pid: str) -> None:
        super().__init__(f"{path} is locked by another process{f' (pid {pid})' if pid else ''}")
        self.pid = pid


def held_by(path: str | os.PathLike) -> str | None:
    """Who holds ``path``'s lock: the pid it wrote ('' when it wrote none), or None when nobody does (or there is
    no lock file). Writes nothing; takes a shared lock for an instant (a server starting in that instant is
    refused as if the store were in use, and may be started again)."""
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return os.read(fd, 32).decode(errors="replace").strip()
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def lock_exclusive(path: str | os.PathLike) -> int:
    """An exclusive flock on ``path`` (created if missing) holding this process's pid; the returned
    descriptor holds the lock until it is closed (or the process dies, kill -9 included)."""
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        pid = os.read(fd, 32).decode(errors="replace").strip()
        os.close(fd)
        raise HeldLock(path, pid) from None
    os.ftruncate(fd, 0)
    os.write(fd, str(os.getpid()).encode())
    return fd
