"""The serving benchmark's machine-stall probe (benchmarks/stall_probe.py): its interval overlap test
against a brute-force check, and a real probe run."""
from __future__ import annotations

import time

import numpy as np
from repo_scripts import load_script


def probe_module():
    return load_script("benchmarks/stall_probe.py")


def test_overlaps_matches_brute_force():
    overlaps = probe_module().overlaps
    rng = np.random.default_rng(0)
    for n_stalls in (0, 1, 5, 40):
        s0 = rng.uniform(0, 10, n_stalls)
        stalls = np.c_[s0, s0 + rng.uniform(0, 0.5, n_stalls)]  # unsorted, some nested/overlapping
        a = rng.uniform(0, 10, 500)
        b = a + rng.uniform(0, 0.3, 500)
        want = np.array([((stalls[:, 0] < y) & (stalls[:, 1] > x)).any() for x, y in zip(a, b)], bool)
        assert (overlaps(a, b, stalls) == want).all()


def test_probe_records_every_cpu_and_summarises():
    m = probe_module()
    with m.StallProbe() as p:
        time.sleep(0.5)
    t = p.samples[:, 0]
    assert len(p.samples) >= 100 * len(p.cpus)  # ~1 ms apart on each CPU, even on a busy machine
    assert (p.samples[:, 1] > -1e-4).all()  # oversleeps, never early
    s = p.summary(threshold_ms=0.0)  # every sample counts as a stall at 0 ms
    assert s["stalls"] == len(p.samples) and s["cpus"] == len(p.cpus) and 0.3 < s["seconds"] < 5
    assert len(p.stalls(t.min(), t.min() + 0.1, threshold_ms=0.0)) < len(p.samples)


def test_an_orphaned_probe_stops(tmp_path):
    """A probe whose benchmark died must not keep a real-time process waking every millisecond."""
    import os
    import subprocess
    import sys

    from repo_scripts import ROOT

    # a middle process starts the probe child and exits at once, orphaning it
    code = (f"import subprocess, sys; p = subprocess.Popen([sys.executable, {str(ROOT / 'benchmarks' / 'stall_probe.py')!r}, "
            f"'--child', '0', {str(tmp_path / 'x.npy')!r}], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, "
            "text=True); "
            "p.stdout.readline(); print(p.pid)")
    pid = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout)
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
        except OSError:
            break  # gone
        if state == "Z":
            break  # exited; waiting for whichever process adopted it to reap it
        time.sleep(0.2)
    else:
        os.kill(pid, 9)
        raise AssertionError("the orphaned probe kept running")
