"""CPU placement for the serving benchmark: run the server on some cores and the stations on others
(``--server-cpus 0,1 --station-cpus 2-15`` on a bigger machine), so the stations' CPU is not taken from
the server's -- as with real stations, which are other machines. Linux only (``os.sched_setaffinity``)."""
from __future__ import annotations

import contextlib
import os
from typing import Iterator


def parse_cpus(spec: str | None) -> frozenset[int] | None:
    """``"0,1"`` / ``"2-15"`` / ``"0,4-7"`` -> CPU numbers; None or ``""`` -> None (no pinning)."""
    if not spec:
        return None
    cpus: set[int] = set()
    for part in spec.split(","):
        lo, _, hi = part.strip().partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()) or (hi and int(hi) < int(lo)):
            raise ValueError(f"bad CPU list {spec!r} (want e.g. 0,1 or 2-15)")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    have = available()
    if have is not None and not cpus <= have:
        raise ValueError(f"CPUs {sorted(cpus - have)} are not available here (this process may use {sorted(have)})")
    return frozenset(cpus)


def available() -> frozenset[int] | None:
    return frozenset(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


@contextlib.contextmanager
def pinned(cpus: frozenset[int] | None) -> Iterator[None]:
    """Every thread of this process on ``cpus`` inside the block (threads started inside inherit it);
    back to what each had afterwards (threads started inside: to what this thread had). None: no change."""
    if cpus is None or not hasattr(os, "sched_setaffinity"):
        yield
        return
    before = {}
    for tid in _threads():
        with contextlib.suppress(OSError):  # (a thread that ended meanwhile)
            before[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cpus)
    default = before.get(os.getpid(), available())
    try:
        yield
    finally:
        for tid in _threads():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, before.get(tid, default))


def pin_child(cpus: frozenset[int] | None):
    """A ``preexec_fn`` for subprocess.Popen that puts the child (and what it starts) on ``cpus``."""
    if cpus is None:
        return None
    return lambda: os.sched_setaffinity(0, cpus)


def cpu_model() -> str | None:
    """The CPU's model name (``/proc/cpuinfo``; None elsewhere): VMs here have come on CPUs whose
    featurizing and transport speeds differ 2.5-4x, which moves every ratio of the serving benchmark."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None
