"""Memory on the serving path: fresh arrays faulted in ahead of use, freed memory kept for reuse.

The first write to each page of a new allocation is a page fault. On bare metal that is ~0.1 ms per
2 MB, but on VMs whose host backs guest memory lazily (Firecracker, ballooned or overcommitted
clouds) it is the host's fault too: this project's CI machine writes fresh memory at 75-145 MB/s
(``python benchmarks/grow.py`` measures it), so a server array that grows 2 MB costs 15-27 ms on
whichever thread first touches it -- the committer, under the server's lock, with every station
waiting. :func:`populate` asks the kernel to fault the pages in now (``MADV_POPULATE_WRITE``, Linux
5.14+), which leaves the contents as they are, so it may run in a background thread while the array
is in use. :func:`reserve` gives an array address space for the largest store up front, so it never
moves (a moved array is faulted in again). :func:`keep_freed_memory` stops malloc from handing freed
memory back to the kernel, so the transient buffers of each micro-batch (featurizer, fold) reuse
pages the process already has.
"""
from __future__ import annotations

import ctypes
import math
import mmap
import sys
import threading

import numpy as np

MADV_NOHUGEPAGE, MADV_POPULATE_WRITE = 15, 23
PAGE = 4096
CHUNK = 256 << 10        # populate this much per call: it holds the process's mmap lock meanwhile
MIN_BYTES = 1 << 20      # smaller arrays are not worth a thread
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3   # glibc mallopt parameters
MMAP_THRESHOLD_MAX = 32 << 20                 # glibc's largest accepted mmap threshold (64-bit)
MAP_NORESERVE = 0x4000                        # Linux: address space only, no commit charge

_libc = _mallopt = None
if sys.platform.startswith("linux"):
    try:
        _libc = ctypes.CDLL(None, use_errno=True)
        _libc.madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
        _libc.madvise.restype = ctypes.c_int
        _mallopt = getattr(_libc, "mallopt", None)  # glibc (not musl)
    except (OSError, AttributeError):
        _libc = _mallopt = None


def keep_freed_memory() -> bool:
    """Process-wide: blocks up to 32 MB come from malloc's heap rather than fresh mmaps, and the heap
    is not trimmed back to the kernel (up to 2 GB of free heap is kept), so memory freed after one
    micro-batch serves the next without new page faults. The process's resident size then stays near
    its peak. ``qoq serve`` and its featurizer child call it at start. False where malloc is not
    glibc's (nothing changed)."""
    if _mallopt is None:
        return False
    mmap_ok = _mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
    trim_ok = _mallopt(M_TRIM_THRESHOLD, 2**31 - 1) == 1
    return mmap_ok and trim_ok


def populate(a: np.ndarray) -> bool:
    """Fault in every whole page of ``a`` for writing, without changing its contents (the GIL is
    released meanwhile). False where the kernel cannot (not Linux, older than 5.14): then nothing
    happened and the pages fault on first use as usual."""
    if _libc is None or not a.flags.c_contiguous or a.nbytes < PAGE:
        return False
    start = -(-a.ctypes.data // PAGE) * PAGE
    end = (a.ctypes.data + a.nbytes) // PAGE * PAGE
    # 4 KB pages: a 2 MB huge page is one fault of ~27 ms on a lazily backed VM, under the mmap lock
    # that every other thread's mmap/munmap then waits for
    _libc.madvise(start, end - start, MADV_NOHUGEPAGE)
    for lo in range(start, end, CHUNK):
        if _libc.madvise(lo, min(CHUNK, end - lo), MADV_POPULATE_WRITE) != 0:
            return False
    return True


def populate_in_background(a: np.ndarray) -> threading.Thread | None:
    """:func:`populate` in a daemon thread (which keeps ``a`` alive until done); None if ``a`` is small."""
    if _libc is None or a.nbytes < MIN_BYTES:
        return None
    t = threading.Thread(target=populate, args=(a,), name="qoq-populate", daemon=True)
    t.start()
    return t


def reserve(rows: int, row_shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray | None:
    """A writable ``[rows, *row_shape]`` array over anonymous memory that is reserved, not committed
    (``MAP_NORESERVE``): a page exists once written, so the array can be sized for the largest store
    up front and never has to move (a doubling array faults in ~3x what its rows need, and frees the
    old copy). None where that is not possible (not Linux, strict overcommit, an address-space limit):
    then the caller grows by doubling."""
    if not sys.platform.startswith("linux"):
        return None
    n = rows * math.prod(row_shape)
    try:
        mm = mmap.mmap(-1, n * np.dtype(dtype).itemsize, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | MAP_NORESERVE,
                       prot=mmap.PROT_READ | mmap.PROT_WRITE)
    except (OSError, ValueError, OverflowError):
        return None
    return np.frombuffer(mm, dtype, count=n).reshape(rows, *row_shape)
