"""The in-process references of benchmarks/serve.py, measured in the same run as the server: a small
index to serve (synthetic archive + briefly trained policy), the featurizer + scorer at fixed batch sizes
and at a server run's batch mix, and the server's pipeline without gRPC (``LiveScorer.submit``)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def build_index(root: Path, hidden: int, proj_dim: int, obs_dim: int = 23, act_dim: int = 7,
                policy_name: str = "mlp", n_validation: int = 4, steps: int = 60) -> Path:
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine
    from qoq.indexer.policies import build, save_checkpoint
    from qoq.indexer.train import TrainConfig, train_policy
    from qoq.indexer.trajectory import Trajectory

    rng = np.random.default_rng(0)
    w = rng.normal(size=(obs_dim, act_dim))
    n = max(8, 2 * n_validation)
    trajs = [Trajectory(f"d{i}", o, o @ w + 0.1 * rng.normal(size=(steps, act_dim)))
             for i, o in enumerate(rng.normal(size=(n, steps, obs_dim)))]
    if policy_name == "transformer":  # the paper's policy as `qoq eval paper` trains it (width, history 4)
        policy = build("transformer", obs_dim=obs_dim, action_dim=act_dim, d_model=hidden, ff=4 * hidden, history=4)
    else:
        policy = build("mlp", obs_dim=obs_dim, action_dim=act_dim, hidden=hidden)
    train_policy(policy, trajs, TrainConfig(steps=50), progress=False)
    ckpt = save_checkpoint(policy, root / "policy.pt")
    eng = Engine.create(policy_name, ckpt, projector=ProjectorConfig(proj_dim=proj_dim))
    eng.add_validation(trajs[:n_validation])
    return eng.save(root / "index")


def best_threads(index: Path) -> int:
    """The torch intra-op thread count that featurizes fastest here (1 or the default): the
    in-process references use it, so the server is compared with in-process at its best (on a busy
    2-core box two OpenMP threads can be many times slower than one)."""
    import torch
    from qoq.indexer.engine import Engine

    default = torch.get_num_threads()
    eng = Engine.load(index, batch_size=64)
    rng = np.random.default_rng(1)
    o = rng.normal(size=(16, eng.history, eng.obs_dim)).astype(np.float32)
    a = rng.normal(size=(16, eng.action_dim)).astype(np.float32)
    best = (float("inf"), default)
    for t in sorted({1, default}):
        torch.set_num_threads(t)
        eng.featurize_windows(o, a)
        t0 = time.perf_counter()
        for _ in range(5):
            eng.featurize_windows(o, a)
        best = min(best, (time.perf_counter() - t0, t))
    torch.set_num_threads(best[1])
    return best[1]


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


def in_process_mix(index: Path, seconds: float, sizes: dict) -> dict:
    """featurize_windows + score_vectors replaying the micro-batch sizes a server run formed (in
    their proportions): the like-for-like reference for that run's throughput."""
    from qoq.indexer.engine import Engine

    sizes = {int(b): int(n) for b, n in sizes.items() if int(n) > 0}
    if not sizes:
        return {}
    eng = Engine.load(index, batch_size=max(max(sizes), 64))
    rng = np.random.default_rng(1)
    big = max(sizes)
    o = rng.normal(size=(big, eng.history, eng.obs_dim)).astype(np.float32)
    a = rng.normal(size=(big, eng.action_dim)).astype(np.float32)
    scale = max(1, min(sizes.values()))
    order = [b for b, n in sorted(sizes.items()) for _ in range(max(1, round(n / scale)))]
    order = [order[(i * 7919) % len(order)] for i in range(len(order))] if len(order) > 1 else order
    eng.score_vectors(eng.featurize_windows(o, a))  # warm-up
    n, i, t0 = 0, 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        b = order[i % len(order)]
        eng.score_vectors(eng.featurize_windows(o[:b], a[:b]))
        n += b
        i += 1
    return {"mean_batch": n / max(1, i), "pairs_per_s": n / (time.perf_counter() - t0)}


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


def interleaved(addr: str, index: Path, rounds: int, seconds: float, windows: tuple[int, ...], obs_dim: int,
                act_dim: int, client: str = "aio", accept_wait: float | None = None, stations: int = 16,
                batch: int = 16, ref_cpus: frozenset[int] | None = None) -> dict:
    """``rounds`` rounds of ``stations`` stations flat out at each window (pairs in flight per station)
    against the server at ``addr``, with the in-process featurizer + scorer (``batch``) measured in this
    process, while the server idles, before the first round and after each: a round's ratios are over the
    mean of the references on either side of it. On a machine whose speed drifts by more than the
    effects measured, the medians over rounds (:func:`round_summary`) are the numbers to quote. ``ref_cpus``:
    the references run on these CPUs (the server's, when it is pinned)."""
    from cpus import pinned
    from stations import run_streams

    def reference() -> float:
        with pinned(ref_cpus):
            return in_process(index, seconds, batch)["pairs_per_s"]

    refs = [reference()]
    out = []
    for i in range(rounds):
        rates = {w: run_streams(addr, stations, 0.0, seconds, obs_dim, act_dim, f"round{i}_w{w}", w, client=client,
                                accept_wait=accept_wait)["pairs_per_s"] for w in windows}
        refs.append(reference())
        out.append({"in_process_before": refs[-2], "in_process_after": refs[-1],
                    "pairs_per_s": {f"window_{w}": v for w, v in rates.items()}})
    return {"stations": stations, "in_process_batch": batch, "client": client, **round_summary(out)}


def round_summary(rounds: list[dict]) -> dict:
    """Each round's served rate over the mean of its two in-process references, per window (added to
    each round's dict as ``vs_in_process``), and the median / min / max of those ratios over the rounds."""
    import statistics

    for r in rounds:
        ref = (r["in_process_before"] + r["in_process_after"]) / 2
        r["vs_in_process"] = {k: v / ref for k, v in r["pairs_per_s"].items()}
    keys = list(rounds[0]["pairs_per_s"]) if rounds else []
    ratios = {k: [r["vs_in_process"][k] for r in rounds] for k in keys}
    return {"rounds": rounds,
            "median_vs_in_process": {k: statistics.median(v) for k, v in ratios.items()},
            "min_vs_in_process": {k: min(v) for k, v in ratios.items()},
            "max_vs_in_process": {k: max(v) for k, v in ratios.items()},
            "median_pairs_per_s": {k: statistics.median(r["pairs_per_s"][k] for r in rounds) for k in keys}}
