"""Batch re-ranking on Ray Data (``qoq rank --engine ray``; ``pip install -e '.[ray]'`` in the QoQ checkout).

The archive is cut into blocks of whole trajectories; ``map_batches`` sends each block to a pool of
stateful :class:`_FeaturizeActor` s, each of which loads the policy, projector and validation index
once (``Engine.load(index_dir)``: the index directory is the broadcast, read by every actor) and
returns, per trajectory, its pair scores (``Engine.featurize`` + ``Engine.score_vectors``). The
driver groups them back by trajectory in archive order and ranks with ``Engine.ranking``: the math
is the engine's, so the numbers are those of single-process ``qoq rank`` (up to float32 batching
noise in the gradients, ~1e-7).

Limitation: the driver reads the archive (every importer in :mod:`qoq.indexer.formats`) and puts the
blocks in Ray's object store; on a multi-node cluster the index directory and checkpoint must be on
a path every node can read.
"""
from __future__ import annotations

import json
import os
import re
import signal
import threading
import warnings
from typing import Sequence

import numpy as np

from .errors import InvalidInput, QoQError, Terminated
from .scoring import Aggregate, TrajectoryScore, split_by_trajectory
from .trajectory import Trajectory, validate_all


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ModuleNotFoundError:
        raise InvalidInput("--engine ray needs Ray Data: pip install -e '.[ray]' in the QoQ checkout (ray[data], "
                           "pyarrow)") from None
    return ray


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """A ``RAY_ADDRESS`` of the form ``host:port`` or ``ray://host:port`` must take a TCP connection within
    ``timeout`` s: Ray itself retries an address nobody answers on for minutes (5 min measured) before it
    fails. Other forms (``auto``, ``local``, a URL) are Ray's to judge."""
    import socket

    addr = address.strip()
    hostport = addr[len("ray://"):] if addr.startswith("ray://") else addr
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or "/" in hostport or not host:
        return
    host = host.strip("[]")  # (an IPv6 literal)
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        why = f"timed out after {timeout:g} s" if isinstance(e, TimeoutError) else (e.strerror or str(e))
        raise InvalidInput(f"RAY_ADDRESS {address}: no Ray cluster answers there ({why}); "
                           "start one (`ray start --head`), fix the address, or unset RAY_ADDRESS to run Ray on "
                           "this machine") from None


class _FeaturizeActor:
    """One per Ray worker: the engine is loaded once, then scores block after block."""

    def __init__(self, index_dir: str, batch_size: int, checkpoint: str | None, aggregate: str, threads: int) -> None:
        import torch

        from .engine import Engine

        torch.set_num_threads(max(1, threads))
        self.engine = Engine.load(index_dir, batch_size, checkpoint=checkpoint, verify=False)  # (the driver checked it)
        self.aggregate = aggregate

    def __call__(self, batch: dict) -> dict:
        order, tids, blobs, errors, zeros = [], [], [], [], []
        for k in range(len(batch["start"])):
            trajs = _decode(batch, k)
            try:  # chunked to ~512 MB of vectors, as the local engine (an exact index's are large)
                parts, zero = [], {}
                for _, part in self.engine.score_chunks(trajs, (self.aggregate,), zero_gradients=zero):
                    parts.append(part[self.aggregate])
                scores = np.concatenate(parts)
            except QoQError as e:  # a data error is the driver's one-line error, not an actor's traceback
                order.append(int(batch["start"][k]))
                tids.append("")
                blobs.append(b"")
                errors.append(str(e))
                zeros.append(0)
                continue
            for i, (t, part) in enumerate(zip(trajs, split_by_trajectory(scores, [len(t) for t in trajs]))):
                order.append(int(batch["start"][k]) + i)
                tids.append(t.trajectory_id)
                blobs.append(np.asarray(part, np.float64).tobytes())
                errors.append("")
                zeros.append(zero.get(t.trajectory_id, 0))  # (warned on the driver: a worker's log is not seen)
        return {"order": np.asarray(order, np.int64), "trajectory_id": np.asarray(tids, dtype=object),
                "pair_scores": np.asarray(blobs, dtype=object), "error": np.asarray(errors, dtype=object),
                "zero_pairs": np.asarray(zeros, np.int64)}


def _blocks(trajectories: Sequence[Trajectory], per_block: int) -> list[dict]:
    """Blocks of whole trajectories as plain typed columns (ids as JSON, arrays as raw float32 bytes):
    nothing is pickled."""
    out = []
    for start in range(0, len(trajectories), per_block):
        chunk = trajectories[start:start + per_block]
        out.append({"start": start, "ids": json.dumps([t.trajectory_id for t in chunk]),
                    "lengths": np.asarray([len(t) for t in chunk], np.int64).tobytes(),
                    "obs_dim": int(chunk[0].obs.shape[1]), "action_dim": int(chunk[0].action.shape[1]),
                    "obs": np.concatenate([t.obs for t in chunk]).astype(np.float32).tobytes(),
                    "action": np.concatenate([t.action for t in chunk]).astype(np.float32).tobytes(),
                    # a cropped trajectory's earlier observations (Trajectory.context: its first windows)
                    "context_lengths": np.asarray([0 if t.context is None else len(t.context) for t in chunk],
                                                  np.int64).tobytes(),
                    "context": np.concatenate([t.obs[:0] if t.context is None else t.context for t in chunk])
                    .astype(np.float32).tobytes()})
    return out


def _decode(batch: dict, k: int) -> list[Trajectory]:
    ids = json.loads(batch["ids"][k])
    lengths = np.frombuffer(batch["lengths"][k], np.int64)
    obs = np.frombuffer(batch["obs"][k], np.float32).reshape(-1, int(batch["obs_dim"][k]))
    act = np.frombuffer(batch["action"][k], np.float32).reshape(-1, int(batch["action_dim"][k]))
    cuts = np.cumsum(lengths)[:-1]
    c_len = np.frombuffer(batch["context_lengths"][k], np.int64)
    ctx = np.split(np.frombuffer(batch["context"][k], np.float32).reshape(-1, obs.shape[1]), np.cumsum(c_len)[:-1])
    return [Trajectory(t, o, a, context=c if len(c) else None)
            for t, o, a, c in zip(ids, np.split(obs, cuts), np.split(act, cuts), ctx)]


WORKER_RETRIES = 2  # restarts of a worker that died, and retries of the block it held, before the job fails


def _worker_failure(ray, e: Exception, per_block: int) -> str:
    """One line for a failed Ray job (Ray's own message is a multi-line traceback): workers that kept dying
    (a crash or out-of-memory kill in the policy), or an error raised in a worker (its cause)."""
    x = ray.exceptions
    died = tuple(getattr(x, n) for n in ("RayActorError", "WorkerCrashedError", "OutOfMemoryError") if hasattr(x, n))
    text = str(e)
    if isinstance(e, died) or isinstance(getattr(e, "cause", None), died):
        first = next((line.strip() for line in text.splitlines() if line.strip()), "")[:300]
        return (f"Ray workers died {WORKER_RETRIES + 1} times on a block of {per_block} trajectories "
                f"({type(e).__name__}: {first}); run it with --engine local to see why, or give each worker "
                "more memory (a smaller --block-size or --batch-size)")
    # the worker's traceback travels as text (the chain's exceptions do not): its last "Name: message" line before
    # Ray's wrappers (ray.exceptions.*) is the error that ended the block -- earlier ones are its context (e.g.
    # vmap's refusal of data-dependent control flow, which the per-pair loop then ran past)
    errors = [m.group(0) for m in re.finditer(r"^([A-Za-z_][\w.]*): (.+)$", text, re.M) if not m.group(1).startswith("ray.")]
    root = errors[-1] if errors else f"{type(e).__name__}: {text.splitlines()[0] if text else ''}"
    return f"a Ray worker failed: {root[:300]} (run it with --engine local for the traceback)"


def score_ray(index_dir: str | os.PathLike, trajectories: Sequence[Trajectory], aggregate: Aggregate = "max",
              num_workers: int = 2, batch_size: int = 64, checkpoint: str | None = None,
              trajectories_per_block: int = 16, threads_per_worker: int = 1,
              num_gpus: float | None = None, own_ray: bool = False) -> np.ndarray:
    """Pair scores of every pair of ``trajectories`` (concatenated in order), computed on Ray: the caller's
    (``ray.init`` before), else one started here and left up for later calls. ``own_ray`` (the command line):
    a Ray started here is shut down when the call ends, and a SIGTERM meanwhile ends the work as Ctrl-C does
    -- Ray's own handler exited 15 or aborted (134) with a C++ stack dump, and left its dashboard and
    runtime-env agents running."""
    ray = _ray()
    trajectories = list(trajectories)
    # on the driver first: a mismatched checkpoint or wrong dims are one clear error, not an actor's traceback
    from .engine import Engine, warn_zero_gradients

    eng = Engine.load(index_dir, batch_size=batch_size, checkpoint=checkpoint, device="cpu")  # (no GPU context here)
    validate_all(trajectories, eng.obs_dim, eng.action_dim)
    del eng
    if num_workers < 1 or trajectories_per_block < 1:
        raise InvalidInput("num_workers and trajectories_per_block must be >= 1")
    if aggregate not in ("max", "mean"):
        raise InvalidInput(f"aggregate must be 'max' or 'mean', got {aggregate!r}")
    if ray.is_initialized():
        return _score_on(ray, index_dir, trajectories, aggregate, num_workers, batch_size, checkpoint,
                         trajectories_per_block, threads_per_worker, num_gpus)
    if not own_ray:
        _init(ray, num_workers)
        return _score_on(ray, index_dir, trajectories, aggregate, num_workers, batch_size, checkpoint,
                         trajectories_per_block, threads_per_worker, num_gpus)
    main = threading.current_thread() is threading.main_thread()
    before = signal.getsignal(signal.SIGTERM) if main else None
    try:
        if main:  # (before ray.init too, which puts its own in, and again after it)
            signal.signal(signal.SIGTERM, _terminate_as_interrupt)
        _init(ray, num_workers)
        if main:
            signal.signal(signal.SIGTERM, _terminate_as_interrupt)
        return _score_on(ray, index_dir, trajectories, aggregate, num_workers, batch_size, checkpoint,
                         trajectories_per_block, threads_per_worker, num_gpus)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        if main:
            signal.signal(signal.SIGTERM, before if before is not None else signal.SIG_DFL)


def _init(ray, num_workers: int) -> None:
    if os.environ.get("RAY_ADDRESS"):  # a running cluster (`ray start`): join it; its size is its own
        check_ray_address(os.environ["RAY_ADDRESS"])
        ray.init(log_to_driver=False, configure_logging=False)
    else:
        ray.init(num_cpus=max(num_workers, os.cpu_count() or 1), include_dashboard=False,
                 log_to_driver=False, configure_logging=False)


def _terminate_as_interrupt(signum: int, _frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # (repeats: ignored while Ray shuts down)
    raise Terminated(signum)


def _score_on(ray, index_dir: str | os.PathLike, trajectories: list[Trajectory], aggregate: Aggregate,
              num_workers: int, batch_size: int, checkpoint: str | None, trajectories_per_block: int,
              threads_per_worker: int, num_gpus: float | None) -> np.ndarray:
    from .engine import warn_zero_gradients

    if num_gpus is None:
        num_gpus = 1.0 if ray.cluster_resources().get("GPU", 0) >= 1 else 0.0
    items = _blocks(trajectories, trajectories_per_block)
    blocks = ray.data.from_items(items)
    kw = dict(batch_size=1, batch_format="numpy",  # (absolute paths: a `ray start` cluster's workers run elsewhere)
              fn_constructor_kwargs={"index_dir": os.path.abspath(index_dir), "batch_size": batch_size,
                                     "checkpoint": None if checkpoint is None else os.path.abspath(checkpoint),
                                     "aggregate": aggregate, "threads": threads_per_worker},
              # (no more actors than blocks: each loads the engine, and Ray warned of the idle ones)
              compute=ray.data.ActorPoolStrategy(size=max(1, min(num_workers, len(items)))), num_cpus=1,
              num_gpus=num_gpus)
    try:  # (Ray's default, -1, restarted a worker that died on a block, and retried the block, for ever)
        with warnings.catch_warnings():  # (remote args as keywords: deprecated in Ray 2.61, no other way yet)
            warnings.simplefilter("ignore", DeprecationWarning)
            ds = blocks.map_batches(_FeaturizeActor, **kw, max_restarts=WORKER_RETRIES, max_task_retries=WORKER_RETRIES)
    except TypeError:  # a Ray without remote args as keywords (to be removed in 2.64): its own retries
        ds = blocks.map_batches(_FeaturizeActor, **kw)
    try:
        rows = ds.take_all()
    except ray.exceptions.RayError as e:
        raise InvalidInput(_worker_failure(ray, e, trajectories_per_block)) from None
    failed = sorted((int(r["order"]), r["error"]) for r in rows if r["error"])
    if failed:
        raise InvalidInput(failed[0][1])
    warn_zero_gradients({str(r["trajectory_id"]): int(r["zero_pairs"])
                         for r in sorted(rows, key=lambda r: int(r["order"])) if int(r["zero_pairs"])})
    by_order = {int(r["order"]): r for r in rows}
    if sorted(by_order) != list(range(len(trajectories))):
        raise InvalidInput(f"Ray returned {len(by_order)} trajectories for {len(trajectories)}")  # never silent loss
    parts = []
    for i, t in enumerate(trajectories):
        r = by_order[i]
        if r["trajectory_id"] != t.trajectory_id:
            raise InvalidInput(f"Ray result {i} is {r['trajectory_id']!r}, expected {t.trajectory_id!r}")
        part = np.frombuffer(r["pair_scores"], np.float64)
        if len(part) != len(t):
            raise InvalidInput(f"trajectory {t.trajectory_id}: {len(part)} pair scores for {len(t)} pairs")
        parts.append(part)
    return np.concatenate(parts)


def rank_ray(index_dir: str | os.PathLike, trajectories: Sequence[Trajectory], budget: int | None = None,
             aggregate: Aggregate = "max", **kw) -> tuple[list[TrajectoryScore], np.ndarray]:
    """``Engine.rank`` on Ray: the ranking and the pair scores (concatenated in archive order)."""
    from .engine import Engine

    trajectories = list(trajectories)
    scores = score_ray(index_dir, trajectories, aggregate, **kw)
    return Engine.ranking(trajectories, scores, budget), scores
