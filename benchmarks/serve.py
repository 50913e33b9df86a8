"""Serving benchmark: 1, 4, 16 concurrent ScoreStream stations at sensor rate (20 Hz) and flat out,
pairs/s and p50/p99 latency, next to the in-process featurizer (featurize_windows + score_vectors)
measured in the same run, and next to the server's own pipeline without gRPC (``LiveScorer.submit``
of 16-pair micro-batches of 16 open trajectories: featurize + score + durable store), which is the
like-for-like reference for 16 stations flat out (each station has one pair in flight, so the server
forms micro-batches of at most 16).

    python benchmarks/serve.py --out serve.json [--quick] [--index DIR]

Without ``--index`` it builds a synthetic archive, trains a small mlp and builds an index first.
The server runs as a subprocess (``python -m qoq.cli serve --insecure --port 0``); the stations are
threads of this process.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def build_index(root: Path, hidden: int, proj_dim: int, obs_dim: int = 23, act_dim: int = 7) -> Path:
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine
    from qoq.indexer.policies import build, save_checkpoint
    from qoq.indexer.train import TrainConfig, train_policy
    from qoq.indexer.trajectory import Trajectory

    rng = np.random.default_rng(0)
    w = rng.normal(size=(obs_dim, act_dim))
    trajs = [Trajectory(f"d{i}", o, o @ w + 0.1 * rng.normal(size=(60, act_dim)))
             for i, o in enumerate(rng.normal(size=(8, 60, obs_dim)))]
    policy = build("mlp", obs_dim=obs_dim, action_dim=act_dim, hidden=hidden)
    train_policy(policy, trajs, TrainConfig(steps=50), progress=False)
    ckpt = save_checkpoint(policy, root / "policy.pt")
    eng = Engine.create("mlp", ckpt, projector=ProjectorConfig(proj_dim=proj_dim))
    eng.add_validation(trajs[:4])
    return eng.save(root / "index")


def in_process(index: Path, seconds: float, batch: int) -> dict:
    from qoq.indexer.engine import Engine

    eng = Engine.load(index, batch_size=max(batch, 64))
    rng = np.random.default_rng(1)
    o = rng.normal(size=(batch, eng.history, eng.obs_dim)).astype(np.float32)
    a = rng.normal(size=(batch, eng.action_dim)).astype(np.float32)
    eng.score_vectors(eng.featurize_windows(o, a))  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        eng.score_vectors(eng.featurize_windows(o, a))
        n += batch
    return {"batch": batch, "pairs_per_s": n / (time.perf_counter() - t0)}


def in_process_live(index: Path, seconds: float, batch: int, store: Path) -> dict:
    """The server's pipeline without gRPC: LiveScorer.submit of ``batch`` pairs of ``batch`` open
    trajectories at a time (featurize + score + durable store), i.e. the micro-batches the server forms
    when ``batch`` stations stream flat out."""
    from qoq.indexer.engine import Engine
    from qoq.server.core import LiveScorer

    eng = Engine.load(index, batch_size=max(batch, 64))
    sc = LiveScorer(eng, str(store), max_batch=256)
    rng = np.random.default_rng(1)
    o = rng.normal(size=(batch, eng.obs_dim)).astype(np.float32)
    a = rng.normal(size=(batch, eng.action_dim)).astype(np.float32)
    step, n = 0, 0
    try:
        [f.result() for f in sc.submit([(f"w{k}", 0, o[k], a[k]) for k in range(batch)])]  # warm-up
        step, t0 = 1, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            [f.result() for f in sc.submit([(f"w{k}", step, o[k], a[k]) for k in range(batch)])]
            step += 1
            n += batch
        return {"batch": batch, "pairs_per_s": n / (time.perf_counter() - t0)}
    finally:
        sc.close()


def run_streams(addr: str, stations: int, hz: float, seconds: float, obs_dim: int, act_dim: int, tag: str) -> dict:
    from qoq.client import connect

    client = connect(addr)
    lat: list[list[float]] = [[] for _ in range(stations)]
    period = 1.0 / hz if hz else 0.0
    stop = time.perf_counter() + seconds
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(512, obs_dim)).astype(np.float32).tolist()
    act = rng.normal(size=(512, act_dim)).astype(np.float32).tolist()

    def station(k: int) -> None:
        s = client.open(f"{tag}_s{k}")
        t0, i = time.perf_counter() + k * period / max(1, stations), 0
        while True:
            if period:
                time.sleep(max(0.0, t0 + i * period - time.perf_counter()))
            if time.perf_counter() > stop:
                break
            t = time.perf_counter()
            s.send(obs[i % 512], act[i % 512])
            lat[k].append(time.perf_counter() - t)
            i += 1
        s.close()

    t0 = time.perf_counter()
    threads = [threading.Thread(target=station, args=(k,)) for k in range(stations)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t0
    client.close()
    ms = np.concatenate([np.asarray(x) for x in lat]) * 1e3
    return {"stations": stations, "hz": hz or "max", "pairs": int(len(ms)), "pairs_per_s": len(ms) / wall,
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="short runs (about a minute in all)")
    p.add_argument("--index", help="existing index directory (default: build a small one)")
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--proj-dim", type=int, default=2048)
    p.add_argument("--seconds", type=float, help="per configuration (default 4, quick 2.5)")
    a = p.parse_args()
    secs = a.seconds or (2.5 if a.quick else 4.0)
    tmp = Path(tempfile.mkdtemp(prefix="qoq_bench_"))
    index = Path(a.index) if a.index else build_index(tmp, a.hidden, a.proj_dim)
    from qoq.indexer.index import ValidationIndex

    meta = ValidationIndex.load(index).meta
    obs_dim, act_dim = meta["obs_dim"], meta["action_dim"]
    base = {f"batch_{b}": in_process(index, secs, b) for b in (1, 16, 64)}
    live = {f"batch_{b}": in_process_live(index, secs, b, tmp / f"live_store_{b}") for b in (1, 16)}
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "qoq.cli", "serve", "--index", str(index), "--store",
                             str(tmp / "store"), "--port", "0", "--insecure"], stdout=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    if not line.startswith("listening on "):
        proc.kill()
        raise SystemExit(f"server did not start: {line!r}")
    addr = line.split()[-1]
    rows = []
    try:
        run_streams(addr, 2, 0, 1.0, obs_dim, act_dim, "warmup")
        for hz in (20.0, 0.0):
            for n in (1, 4, 16):
                r = run_streams(addr, n, hz, secs, obs_dim, act_dim, f"h{hz}_n{n}")
                rows.append(r)
                print(json.dumps(r), flush=True)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    flat16 = next(r for r in rows if r["stations"] == 16 and r["hz"] == "max")
    rate16 = next(r for r in rows if r["stations"] == 16 and r["hz"] == 20.0)
    ref = base["batch_16"]["pairs_per_s"]
    out = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
           "model": {"policy": meta["policy"], "hidden": a.hidden if not a.index else None,
                     "proj_dim": meta["featurizer"]["projector"]["proj_dim"]},
           "seconds_per_config": secs, "in_process": base, "in_process_live_scorer": live, "server": rows,
           "summary": {"flat_out_16_vs_in_process_batch16": flat16["pairs_per_s"] / ref,
                       "flat_out_16_vs_in_process_live_scorer_batch16": flat16["pairs_per_s"] / live["batch_16"]["pairs_per_s"],
                       "flat_out_16_vs_in_process_batch64": flat16["pairs_per_s"] / base["batch_64"]["pairs_per_s"],
                       "p99_ms_16_stations_20hz": rate16["p99_ms"]}}
    Path(a.out).write_text(json.dumps(out, indent=2))
    print(json.dumps(out["in_process"]), json.dumps(live), json.dumps(out["summary"]), sep="\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
