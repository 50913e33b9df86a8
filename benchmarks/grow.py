"""Memory on the serving path (server/pages.py): what first-touch page faults cost on this machine, and
what the server's two counter-measures buy, each measured side by side with the plain way in one run.

    python benchmarks/grow.py --out benchmarks/results/grow.json [--quick]

* ``first_touch``: writing one byte per 4 KB page of a fresh 128 MB allocation, then again (pages mapped).
* ``grow``: the live scorer's growable array (server/state.py ``_Grow``) taking one 8,192-float row per
  append at a paced rate, as the committer does at 16 stations x 20 Hz (and faster): as the server uses it
  (``reserved``: one buffer of reserved address space, faulted in ahead by a background thread), where no
  reservation is possible (``doubling``: buffers prepared and faulted in ahead), and a plain doubling array
  that allocates at the switch and faults pages in on first write: the worst and p99 append times, and the
  CPU seconds of the whole process per 1,000 appends (page faults included, the background threads' too).
  Rounds alternate.
* ``transient``: a 4 MB buffer allocated, filled and freed per "micro-batch" (as featurizer and fold
  do), in a fresh process with and without ``keep_freed_memory()``: p50 / p99 / max per batch.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from qoq.server.state import _Grow

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402


class _DoublingGrow(_Grow):
    """``_Grow`` where no reserved buffer is to be had: it doubles into buffers prepared ahead."""

    RESERVE_MIN_ROW_BYTES = 1 << 62


class _PlainGrow(_DoublingGrow):
    """Doubling without preparing the next buffer: it is allocated at the switch, pages fault on use."""

    def _prepare(self) -> None:
        pass


def first_touch(mb: int = 128) -> dict:
    a = np.empty(mb << 20, np.uint8)
    t = time.perf_counter()
    a[::4096] = 1
    fresh = time.perf_counter() - t
    t = time.perf_counter()
    a[::4096] = 2
    mapped = time.perf_counter() - t
    return {"mb": mb, "fresh_mb_per_s": mb / fresh, "mapped_mb_per_s": mb / mapped}


def grow_round(cls: type, appends: int, rate: float, dim: int) -> dict:
    g = cls(np.zeros((0, dim), np.float32))
    row = np.ones((1, dim), np.float32)
    times = np.empty(appends)
    c0 = time.process_time()
    period, t0 = 1.0 / rate, time.perf_counter()
    for i in range(appends):
        time.sleep(max(0.0, t0 + i * period - time.perf_counter()))
        t = time.perf_counter()
        g.extend(row)
        times[i] = time.perf_counter() - t
    for t in threading.enumerate():  # background fault-in counts too
        if t.name == "qoq-populate":
            t.join()
    cpu = time.process_time() - c0
    ms = times * 1e3
    return {"p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
            "appends_over_10_ms": int((ms > 10).sum()), "rows": g.n, "cpu_s_per_1000_appends": 1e3 * cpu / appends}


_TRANSIENT = """
import json, sys, time
import numpy as np
if sys.argv[1] == "keep":
    from qoq.server.pages import keep_freed_memory
    assert keep_freed_memory()
ms = []
for i in range(int(sys.argv[2])):
    t = time.perf_counter()
    a = np.empty(4 << 20, np.uint8); a[::4096] = 1; del a
    ms.append((time.perf_counter() - t) * 1e3)
    time.sleep(0.02)
ms = np.array(ms[5:])
print(json.dumps({"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}))
"""


def transient(policy: str, batches: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run([sys.executable, "-c", _TRANSIENT, policy, str(batches)], capture_output=True, text=True,
                         env=env, check=True)
    return json.loads(out.stdout)


def main() -> int:
    p = results_file.parser(__doc__)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rounds", type=int, help="alternating rounds per comparison (default 3, quick 1)")
    a = p.parse_args()
    results_file.prepare(a.out)
    rounds = a.rounds or (1 if a.quick else 3)
    appends, batches = (3000, 100) if a.quick else (8000, 300)
    out: dict = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
                 "first_touch": first_touch(), "grow": {}, "transient": {}}
    for rate in (320.0, 1280.0):
        rows: dict[str, list] = {"reserved": [], "doubling": [], "plain": []}
        for _ in range(rounds):
            for name, cls in (("reserved", _Grow), ("doubling", _DoublingGrow), ("plain", _PlainGrow)):
                rows[name].append(grow_round(cls, appends, rate, 8192))
        out["grow"][f"{rate:.0f}_appends_per_s"] = rows
    tr: dict[str, list] = {"keep_freed_memory": [], "default": []}
    for _ in range(rounds):
        tr["keep_freed_memory"].append(transient("keep", batches))
        tr["default"].append(transient("default", batches))
    out["transient"] = tr
    results_file.write(a.out, out)
    print(json.dumps(out["first_touch"]))
    for rate, rows in out["grow"].items():
        for name, rs in rows.items():
            print(f"grow {rate} {name}: max " + " / ".join(f"{r['max_ms']:.1f}" for r in rs) + " ms, p99 "
                  + " / ".join(f"{r['p99_ms']:.2f}" for r in rs) + " ms, CPU per 1000 appends "
                  + " / ".join(f"{r['cpu_s_per_1000_appends']:.2f}" for r in rs) + " s")
    for name, rs in tr.items():
        print(f"transient 4 MB {name}: p99 " + " / ".join(f"{r['p99_ms']:.2f}" for r in rs) + " ms, max "
              + " / ".join(f"{r['max_ms']:.1f}" for r in rs) + " ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
