"""Scheduler-stall probe: how long this machine itself keeps a ready thread off the CPU.

One probe process per CPU, pinned to it and run at real-time priority (SCHED_FIFO, when allowed), sleeps
1 ms in a loop and records how much later than asked it woke. A real-time thread preempts every normal
process at once, so a long oversleep means the CPU ran nothing of ours: the hypervisor took the vCPU
away (or an interrupt storm). benchmarks/serve.py runs the probes beside its sensor-rate scenarios and
reports which latencies overlap such a stall.

    python benchmarks/stall_probe.py --seconds 20      # the machine at rest: stalls over 10 ms, max, time lost
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402

THRESHOLD_MS = 10.0


def _child(cpu: int, out: str) -> None:
    """Probe loop (the subprocess): until SIGTERM, then write ``[[t_start, oversleep_s], ...]`` to ``out``."""
    policy = "normal"
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        policy = "SCHED_FIFO"
    except (AttributeError, OSError, PermissionError):
        pass
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    ts, over = [], []
    clock, sleep = time.perf_counter, time.sleep
    parent = os.getppid()
    print(policy, flush=True)
    while not stop:
        t = clock()
        sleep(0.001)
        ts.append(t)
        over.append(clock() - t - 0.001)
        if len(ts) % 1000 == 0 and os.getppid() != parent:  # orphaned (the benchmark died): no real-time leftovers
            return
    np.save(out, np.c_[ts, over])


class StallProbe:
    """``with StallProbe() as p: ...`` -- then ``p.samples`` is ``[t, oversleep_s]`` of all CPUs
    (``time.perf_counter`` clock: CLOCK_MONOTONIC, shared by the processes of the machine)."""

    def __init__(self, cpus: list[int] | None = None) -> None:
        self.cpus = cpus if cpus is not None else sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
            else list(range(os.cpu_count() or 1))
        self.samples = np.zeros((0, 2))
        self.policy = "?"

    def __enter__(self) -> "StallProbe":
        self._dir = tempfile.mkdtemp(prefix="qoq_stall_")
        self._procs = [subprocess.Popen([sys.executable, __file__, "--child", str(c), str(Path(self._dir) / f"{c}.npy")],
                                        stdout=subprocess.PIPE, text=True) for c in self.cpus]
        self.policy = ",".join(sorted({p.stdout.readline().strip() for p in self._procs}))
        return self

    def __exit__(self, *exc) -> None:
        for p in self._procs:
            p.send_signal(signal.SIGTERM)
        parts = []
        for c, p in zip(self.cpus, self._procs):
            p.wait(10)
            f = Path(self._dir) / f"{c}.npy"
            if f.exists():
                parts.append(np.load(f))
                f.unlink()
        os.rmdir(self._dir)
        self.samples = np.concatenate(parts) if parts else np.zeros((0, 2))

    def stalls(self, t0: float | None = None, t1: float | None = None,
               threshold_ms: float = THRESHOLD_MS) -> np.ndarray:
        """``[start, end]`` of every oversleep over ``threshold_ms`` (within ``[t0, t1]`` if given)."""
        s = self.samples
        if t0 is not None:
            s = s[(s[:, 0] >= t0) & (s[:, 0] <= t1)]
        s = s[s[:, 1] * 1e3 > threshold_ms]
        return np.c_[s[:, 0], s[:, 0] + 0.001 + s[:, 1]]

    def summary(self, t0: float | None = None, t1: float | None = None, threshold_ms: float = THRESHOLD_MS) -> dict:
        s = self.samples if t0 is None else self.samples[(self.samples[:, 0] >= t0) & (self.samples[:, 0] <= t1)]
        span = float(s[:, 0].max() - s[:, 0].min()) if len(s) else 0.0
        st = self.stalls(t0, t1, threshold_ms)
        lost = st[:, 1] - st[:, 0]
        return {"probe": self.policy, "cpus": len(self.cpus), "seconds": span, "threshold_ms": threshold_ms,
                "stalls": int(len(st)), "stalls_per_s": len(st) / span if span else None,
                "max_stall_ms": float(1e3 * lost.max()) if len(st) else 0.0,
                "stalled_ms_per_s_per_cpu": float(1e3 * lost.sum() / span / len(self.cpus)) if span else None}


def overlaps(starts: np.ndarray, ends: np.ndarray, stalls: np.ndarray) -> np.ndarray:
    """Which intervals ``[starts[i], ends[i]]`` overlap one of ``stalls`` (``[start, end]`` rows)."""
    if not len(stalls):
        return np.zeros(len(starts), bool)
    order = np.argsort(stalls[:, 0])
    s0, s1 = stalls[order, 0], np.maximum.accumulate(stalls[order, 1])
    # the last stall starting before an interval's end; it overlaps iff some stall up to it ends after the start
    k = np.searchsorted(s0, ends, side="left") - 1
    return (k >= 0) & (s1[np.maximum(k, 0)] > starts)


def main() -> int:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        _child(int(sys.argv[2]), sys.argv[3])
        return 0
    p = results_file.parser(__doc__)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--out", help="write the summary here as JSON as well")
    a = p.parse_args()
    if a.out:
        results_file.prepare(a.out)
    with StallProbe() as probe:
        time.sleep(a.seconds)
    s = probe.summary()
    print(json.dumps(s))
    if a.out:
        results_file.write(a.out, s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
