import os
import platform
import subprocess
import sys

import numpy as np
import pytest

from qoq.server.pages import populate, populate_in_background


def _kernel_at_least(major: int, minor: int) -> bool:
    try:
        parts = platform.release().split(".")
        return (int(parts[0]), int(parts[1].split("-")[0])) >= (major, minor)
    except (ValueError, IndexError):
        return False


def test_populate_keeps_contents_while_the_array_is_in_use():
    a = np.empty((3000, 1024), np.float32)   # 12 MB, mostly untouched
    a[:1000] = np.arange(1024, dtype=np.float32)
    t = populate_in_background(a)
    a[1000:2000] = 5.0                       # writes while the kernel faults pages in
    if t is not None:
        t.join()
    np.testing.assert_array_equal(a[:1000], np.broadcast_to(np.arange(1024, dtype=np.float32), (1000, 1024)))
    assert (a[1000:2000] == 5.0).all()
    assert populate(a[::2]) is False  # not contiguous: nothing done
    if sys.platform.startswith("linux") and _kernel_at_least(5, 14):
        assert populate(a) is True


_FREE_AFTER = """
import ctypes, sys
import numpy as np
{setup}
class M(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = M
a = np.ones(16 << 20, np.uint8)
del a
print(libc.mallinfo2().fordblks)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc malloc")
def test_keep_freed_memory_keeps_a_freed_block_in_the_process():
    def free_bytes(setup: str) -> int:
        out = subprocess.run([sys.executable, "-c", _FREE_AFTER.format(setup=setup)], capture_output=True, text=True,
                             env={**os.environ, "MALLOC_TRIM_THRESHOLD_": "", "MALLOC_MMAP_THRESHOLD_": ""})
        if "mallinfo2" in out.stderr:
            pytest.skip("glibc without mallinfo2")
        assert out.returncode == 0, out.stderr
        return int(out.stdout.split()[-1])

    assert free_bytes("") < 16 << 20  # by default the 16 MB block goes back to the kernel
    kept = free_bytes("from qoq.server.pages import keep_freed_memory\nassert keep_freed_memory()")
    assert kept >= 16 << 20           # kept in malloc's heap for the next allocation


def test_reserve_gives_a_zeroed_array_that_commits_only_what_is_written():
    from qoq.server.pages import reserve

    def rss_mb() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096 / 2**20

    before = rss_mb()  # (this process holds what earlier tests left: compare with it, not with a constant)
    a = reserve(1 << 20, (1024,), np.float32)  # 4 GB of address space
    if a is None:
        assert not sys.platform.startswith("linux") or open("/proc/sys/vm/overcommit_memory").read().strip() == "2"
        return
    assert a.shape == (1 << 20, 1024) and a.dtype == np.float32 and a.flags.writeable
    assert a[0].sum() == 0 and a[-1].sum() == 0
    a[12345] = 3.0
    assert a[12345].sum() == 3.0 * 1024 and a[12344].sum() == 0
    assert rss_mb() - before < 256  # the 4 GB were reserved, not committed (the rows read and written: 12 KB)
