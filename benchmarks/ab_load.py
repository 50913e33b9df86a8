"""Side-by-side load on this tree's server and another tree's: 64 stations at 20 Hz, 64 and 16 stations flat
out (one pair in flight each), alternating servers over rounds (ABBA) on one machine (this VM's speed drifts between
minutes, so only numbers of one run compare).

    python benchmarks/ab_load.py --baseline-pythonpath OLD --out benchmarks/results/ab_load.json [--rounds 4]

OLD: a folder holding ``qoq/`` whose subpackages link to an older checkout's folders. The server runs as
``qoq serve --aio`` (benchmarks/serve.py ``served``), the stations in this process (benchmarks/stations.py)."""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # (as benchmarks/serve.py: before numpy)

import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import results_file
from serve import served
from serve_reference import build_index

SCENARIOS = [(20.0, 64, 1, "aio"), (0.0, 64, 1, "aio"), (0.0, 16, 1, "aio")]  # (hz, stations, window, client)


def main() -> int:
    p = results_file.parser(__doc__)
    p.add_argument("--out", required=True)
    p.add_argument("--baseline-pythonpath", required=True, help="the other tree's PYTHONPATH (see above)")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--seconds", type=float, default=8.0, help="per flat-out scenario (20 Hz ones: twice it)")
    a = p.parse_args()
    results_file.prepare(a.out)
    tmp = Path(tempfile.mkdtemp(prefix="qoq_ab_"))
    try:
        index = build_index(tmp, 256, 2048)
        from qoq.indexer.index import ValidationIndex

        meta = ValidationIndex.load(index).meta
        rows = []
        for rnd in range(a.rounds):
            trees = [("this_tree", None), ("baseline", a.baseline_pythonpath)]
            for name, path in trees if rnd % 2 == 0 else trees[::-1]:  # (ABBA: neither always runs first)
                env = {**os.environ, "PYTHONUNBUFFERED": "1", **({"PYTHONPATH": path} if path else {})}
                got, _ = served(index, tmp / f"store_{rnd}_{name}", ["--aio"], env, SCENARIOS, a.seconds,
                                2 * a.seconds, meta["obs_dim"], meta["action_dim"], True)
                for r in got:
                    rows.append({"server": name, "round": rnd, **{k: r[k] for k in (
                        "stations", "hz", "pairs_per_s", "p50_ms", "p99_ms", "mean_batch", "server_cpu_us_per_pair",
                        "client_cpu_us_per_pair")}})
                    print(json.dumps(rows[-1]), flush=True)
                shutil.rmtree(tmp / f"store_{rnd}_{name}", ignore_errors=True)
        results_file.write(a.out, {"baseline_pythonpath": a.baseline_pythonpath, "rounds": a.rounds,
                                   "seconds": a.seconds, "rows": rows})
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
