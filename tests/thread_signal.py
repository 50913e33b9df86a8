"""Sending a signal to one thread of another process (Linux ``tgkill``): the kernel may hand a process-directed
signal to any thread that does not block it, and Python runs the handler in the main thread only once that
wakes -- the tests of untimed waits send it to a thread other than the main one, as the kernel may."""
from __future__ import annotations

import ctypes
import errno
import os
import platform
import sys
import time

import pytest

TGKILL = {"x86_64": 234, "aarch64": 131}.get(platform.machine())
needs_tgkill = pytest.mark.skipif(not sys.platform.startswith("linux") or TGKILL is None,
                                  reason="tgkill: a signal to one thread (Linux, x86_64 or aarch64)")


def _takes(pid: int, tid: int, sig: int) -> bool:
    """Whether thread ``tid`` does not block ``sig``; a thread that ended since it was listed does not."""
    try:
        status = open(f"/proc/{pid}/task/{tid}/status").read()
    except (FileNotFoundError, ProcessLookupError):
        return False
    blocked = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigBlk:")), 16)
    return not blocked & (1 << (sig - 1))


def other_threads(pid: int, sig: int) -> list[int]:
    """Threads of ``pid`` but its main one that do not block ``sig`` (threads come and go while this reads)."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except (FileNotFoundError, ProcessLookupError):
        return []
    return [t for t in tids if t != pid and _takes(pid, t, sig)]


def signal_other_thread(pid: int, sig: int) -> None:
    """Send ``sig`` to one thread of ``pid`` other than its main one; a thread that ends before the signal
    reaches it (ESRCH) is passed over for the next."""
    libc = ctypes.CDLL(None, use_errno=True)
    for _ in range(200):
        for tid in other_threads(pid, sig):
            if libc.syscall(TGKILL, pid, tid, sig) == 0:
                return
            err = ctypes.get_errno()
            assert err == errno.ESRCH, os.strerror(err)
        time.sleep(0.005)
    raise AssertionError(f"process {pid} had no thread but its main one that took signal {sig} for 1 s")


def qoq_taking_sigint(*args: str) -> list[str]:
    """The argv of ``python -m qoq.cli ARGS`` with SIGINT handled as Ctrl-C is: a job started in the background
    by a shell (as CI may be) ignores SIGINT, and Python keeps an ignored SIGINT ignored. (Not a ``preexec_fn``:
    Python code between fork and exec in a process with threads -- a gRPC server's -- now and then crashed the
    child with SIGSEGV before it ran.)"""
    import sys

    boot = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "sys.argv[0] = 'qoq'; runpy.run_module('qoq.cli', run_name='__main__', alter_sys=True)")
    return [sys.executable, "-c", boot, *args]
