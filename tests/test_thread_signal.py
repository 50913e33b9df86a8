"""The tgkill helper of the Ctrl-C tests reads /proc while the process it watches starts and ends threads: a
thread listed in ``/proc/PID/task`` may be gone by the time its status is read (CI failed so once)."""
from __future__ import annotations

import select
import signal
import subprocess
import sys
import time

from thread_signal import needs_tgkill, other_threads, signal_other_thread

CHURN = ("import signal, threading, time\n"
         "signal.signal(signal.SIGUSR1, lambda *a: print('got', flush=True))\n"
         "while True:\n"
         "    ts = [threading.Thread(target=time.sleep, args=(0.0005,)) for _ in range(8)]\n"
         "    [t.start() for t in ts]\n"
         "    [t.join() for t in ts]\n")


@needs_tgkill
def test_threads_that_end_while_listed_are_passed_over():
    p = subprocess.Popen([sys.executable, "-c", CHURN], stdout=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)
        deadline, reads = time.monotonic() + 3, 0
        while time.monotonic() < deadline:
            assert all(t != p.pid for t in other_threads(p.pid, signal.SIGINT))
            reads += 1
        assert reads > 100
        got = ""
        for _ in range(50):  # (a thread that ends with the signal still pending takes it along: sent again; a
            signal_other_thread(p.pid, signal.SIGUSR1)  # readline that waited for a lost one hung CI for good)
            if select.select([p.stdout], [], [], 0.2)[0]:
                got = p.stdout.readline().strip()
                break
        assert got == "got"
    finally:
        p.kill()
        p.wait()
    assert other_threads(p.pid, signal.SIGINT) == []  # a process gone has no threads to list
