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
    """Who holds ``path``'s flock: the holder's pid, or None when no process this one can see does (or there is no
    such file). Read from ``/proc/locks`` (Linux), each candidate confirmed by its open descriptors naming the file:
    nothing is locked or written, so a server starting meanwhile is not refused (a probe with a lock of our own
    refused it, naming whatever pid the lock file held). A holder in another pid namespace (a server in another
    container on a shared volume) is not seen. Without ``/proc/locks``: a probe ('' pid)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    try:
        with open("/proc/locks") as f:
            table = f.read()
    except OSError:
        return _held_by_probe(path)
    for line in table.splitlines():
        parts = line.split()  # "1: FLOCK  ADVISORY  WRITE 15739 fe:00:2146336 0 EOF" ("1: -> FLOCK ...": a waiter)
        if len(parts) < 6 or parts[1] != "FLOCK":
            continue
        try:
            inode = int(parts[5].rsplit(":", 1)[1])
        except (ValueError, IndexError):
            continue
        if inode == st.st_ino and _opens(parts[4], st):  # (an overlay file system may name another device)
            return parts[4]
    return None


def _opens(pid: str, st: os.stat_result) -> bool:
    """Whether process ``pid`` holds a descriptor of the file ``st`` is of."""
    fd_dir = f"/proc/{pid}/fd"
    try:
        names = os.listdir(fd_dir)
    except OSError:
        return False
    for n in names:
        try:
            o = os.stat(os.path.join(fd_dir, n))
        except OSError:
            continue
        if (o.st_dev, o.st_ino) == (st.st_dev, st.st_ino):
            return True
    return False


def _held_by_probe(path: str | os.PathLike) -> str | None:
    import fcntl

    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return ""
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
