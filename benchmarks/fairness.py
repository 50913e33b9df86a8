"""Fairness benchmark: the latency of stations recording at 20 Hz beside one stream pipelining pairs flat
out (a station re-streaming an archive with ``qoq stream --window``), next to the same stations with no
flood, on the same server; and, with ``--baseline-pythonpath``, on a server from another qoq tree in
the same run (alternating rounds: this VM's speed drifts between minutes).

    python benchmarks/fairness.py --out benchmarks/results/fairness.json [--baseline-pythonpath OLD]
        [--flood-window 1024] [--stations 8] [--seconds 10] [--rounds 2] [--server-arg=--no-aio]

The server runs as ``qoq serve`` (grpc.aio, and the thread-pool server with ``--compare-thread-pool``);
the 20 Hz stations run in this process (benchmarks/stations.py: latency from when a pair was due to its
score); the flood runs in a child process (its own interpreter) on the aio client with up to
``--flood-window`` pairs in flight. A refused station (RESOURCE_EXHAUSTED) is recorded, not retried.
On a 2-core machine the flood's client and the stations take CPU from the server; both trees share that.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # (as benchmarks/serve.py: before numpy)

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import results_file
from serve import served
from serve_reference import build_index
from stations import run_streams


def _flood(addr: str, seconds: float, window: int, obs_dim: int, act_dim: int) -> None:
    """The child: one stream flat out, ``window`` pairs in flight; prints its pairs/s (or its refusal)."""
    try:
        r = run_streams(addr, 1, 0, seconds, obs_dim, act_dim, f"flood{os.getpid()}", window)
        print(json.dumps({"flood_pairs_per_s": r["pairs_per_s"], "flood_p50_ms": r["p50_ms"]}), flush=True)
    except grpc.RpcError as e:
        print(json.dumps({"flood_refused": f"{e.code().name}: {e.details()}"}), flush=True)


def _stations(addr: str, n: int, seconds: float, obs_dim: int, act_dim: int, tag: str, wait: float | None) -> dict:
    try:
        r = run_streams(addr, n, 20.0, seconds, obs_dim, act_dim, tag, accept_wait=wait)
        return {k: r[k] for k in ("pairs", "p50_ms", "p99_ms", "max_ms", "p50_ms_from_send", "p99_ms_from_send")}
    except grpc.RpcError as e:
        return {"station_refused": f"{e.code().name}: {e.details()}"}


def scenario(a, obs_dim: int, act_dim: int, rnd: int):
    """What runs on each started server: the stations alone, then beside the flood."""
    def then(addr: str, wait: float | None) -> dict:
        quiet = _stations(addr, a.stations, a.seconds, obs_dim, act_dim, f"quiet{rnd}", wait)
        child = subprocess.Popen([sys.executable, __file__, "--_flood", addr, str(a.seconds + 2), str(a.flood_window),
                                  str(obs_dim), str(act_dim)], stdout=subprocess.PIPE, text=True)
        time.sleep(1.0)  # (its stream open and pipelining)
        loud = _stations(addr, a.stations, a.seconds, obs_dim, act_dim, f"loud{rnd}", wait)
        out, _ = child.communicate(timeout=a.seconds + 120)
        flood = json.loads(out.strip().splitlines()[-1]) if out.strip() else {"flood_failed": child.returncode}
        return {"stations_alone": quiet, "stations_beside_flood": loud, **flood}
    return then


def main() -> int:
    p = results_file.parser(__doc__)
    p.add_argument("--out", help="the results file (required)")
    p.add_argument("--index", help="existing index directory (default: build a small mlp one)")
    p.add_argument("--baseline-pythonpath", help="also run a server from this PYTHONPATH (an older qoq tree: "
                   "a folder holding qoq/ whose subpackages link to that tree's folders), alternating rounds")
    p.add_argument("--stations", type=int, default=8, help="20 Hz stations (default 8)")
    p.add_argument("--flood-window", type=int, default=1024, help="the flood's pairs in flight (default 1024)")
    p.add_argument("--seconds", type=float, default=10.0, help="per measurement (default 10)")
    p.add_argument("--rounds", type=int, default=2, help="rounds per server (default 2)")
    p.add_argument("--compare-thread-pool", action="store_true", help="also the thread-pool server (--no-aio)")
    p.add_argument("--server-arg", action="append", default=[], help="extra qoq serve argument (repeatable)")
    p.add_argument("--_flood", nargs=5, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a._flood:
        addr, secs, win, od, ad = a._flood
        _flood(addr, float(secs), int(win), int(od), int(ad))
        return 0
    if not a.out:
        p.error("the following arguments are required: --out")
    results_file.prepare(a.out)
    tmp = Path(tempfile.mkdtemp(prefix="qoq_fair_"))
    try:
        index = Path(a.index) if a.index else build_index(tmp, 256, 2048)
        from qoq.indexer.index import ValidationIndex

        meta = ValidationIndex.load(index).meta
        obs_dim, act_dim = meta["obs_dim"], meta["action_dim"]
        trees = [("this_tree", None)] + [("baseline", a.baseline_pythonpath)] * bool(a.baseline_pythonpath)
        modes = [["--aio"]] + [["--no-aio"]] * a.compare_thread_pool
        runs: list[dict] = []
        for rnd in range(a.rounds):
            for mode in modes:
                for name, path in trees:
                    env = {**os.environ, "PYTHONUNBUFFERED": "1", **({"PYTHONPATH": path} if path else {})}
                    store = tmp / f"store_{rnd}_{name}_{mode[0]}"
                    _, r = served(index, store, [*mode, *a.server_arg], env, [], a.seconds, a.seconds, obs_dim,
                                  act_dim, True, scenario(a, obs_dim, act_dim, rnd))
                    runs.append({"server": name, "mode": mode[0], "round": rnd, **r})
                    print(json.dumps(runs[-1]), flush=True)
                    shutil.rmtree(store, ignore_errors=True)
        summary = {}
        for mode in modes:
            for name, _ in trees:
                rs = [r for r in runs if r["server"] == name and r["mode"] == mode[0]]
                for side in ("stations_alone", "stations_beside_flood"):
                    for key in ("pairs", "p99_ms", "p50_ms_from_send", "p99_ms_from_send"):
                        v = [r[side][key] for r in rs if key in r[side]]
                        summary[f"{name}{mode[0]}_{side}_{key}_median"] = float(np.median(v)) if v else None
                    summary[f"{name}{mode[0]}_{side}_refused"] = sum("station_refused" in r[side] for r in rs)
                summary[f"{name}{mode[0]}_flood_pairs_per_s_median"] = float(np.median(
                    [r.get("flood_pairs_per_s", 0.0) for r in rs]))
        out = {"config": {"stations": a.stations, "flood_window": a.flood_window, "seconds": a.seconds,
                          "rounds": a.rounds, "baseline_pythonpath": a.baseline_pythonpath,
                          "server_args": a.server_arg, "cpus": os.cpu_count()},
               "runs": runs, "summary": summary}
        results_file.write(a.out, out)
        print(json.dumps(summary, indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
