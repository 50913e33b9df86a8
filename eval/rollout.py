"""Closed-loop evaluation of a policy in the Can env (success rate; optionally recorded rollouts).

Policy duck type (provided by the engine)::

    policy.history: int                                  # observation window H >= 1
    policy.act(obs_window: Tensor[B, H, 23]) -> Tensor[B, 7]   # deterministic action, env units

The window holds the last H observations of the episode, the first one repeated before step 0.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from qoq.indexer.trajectory import Trajectory

from .env import OBS_DIM, CanEnv


class Policy(Protocol):
    history: int

    def act(self, obs_window): ...


@dataclass
class RolloutResult:
    init_seeds: list[int]
    success: list[bool]
    steps: list[int]
    trajectories: list[Trajectory] = field(default_factory=list)  # only with record=True
    wall_time_s: float = 0.0

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success)) if self.success else float("nan")  # no episodes: undefined, not 0


def rollout(
    policy: Policy,
    env: CanEnv,
    init_seeds: list[int],
    progress: bool = True,
    record: bool = False,
    horizon: int | None = None,
    stop_on_success: bool = True,
    desc: str = "rollouts",
) -> RolloutResult:
    """Run ``policy`` once from each task initialisation in ``init_seeds``.

    An episode ends at ``horizon`` (default: the env's) or, with ``stop_on_success``, at the first step
    the simulator reports success (robomimic's convention). With ``record=True`` each episode is also
    returned as a :class:`Trajectory` (id ``rollout_<seed>``, success from the simulator).
    """
    import time

    import torch
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    env_done = not horizon  # an explicit horizon may be longer than the env's own (its 'done' is then ignored)
    horizon = int(horizon or env.horizon)
    hist = max(1, int(getattr(policy, "history", 1)))
    result = RolloutResult(list(map(int, init_seeds)), [], [])
    for seed in tqdm(result.init_seeds, desc=desc, disable=not progress):
        obs = env.reset(seed)
        window = np.repeat(obs[None], hist, axis=0)
        obs_log, act_log = [], []
        success = False
        for _ in range(horizon):
            with torch.no_grad():
                a = policy.act(torch.as_tensor(window[None], dtype=torch.float32))
            action = np.asarray(a.detach().cpu().numpy() if hasattr(a, "detach") else a,
                                dtype=np.float64).reshape(-1)
            if record:
                obs_log.append(obs)
                act_log.append(action.astype(np.float32))
            obs, done = env.step(action)
            window = np.concatenate([window[1:], obs[None]]) if hist > 1 else obs[None]
            success = env.is_success()
            if (success and stop_on_success) or (done and env_done):
                break
        result.success.append(bool(success))
        result.steps.append(len(act_log) if record else env.t)
        if record:
            result.trajectories.append(Trajectory(
                f"rollout_{seed}", np.stack(obs_log).reshape(-1, OBS_DIM), np.stack(act_log),
                success=bool(success), meta={"init_seed": seed, "mode": "rollout"},
            ))
    result.wall_time_s = time.perf_counter() - t0
    return result


# ---- parallel rollouts: one persistent env per worker process ---------------------------------
_WORKER_ENV = None


def _exit_with_parent() -> None:
    """A daemon thread of a worker: exits it as soon as the process that started it is gone (SIGKILL, the
    OOM killer): spawn workers outlived a killed ``qoq eval paper``, ~1 GB each, idle for good."""
    import multiprocessing as mp
    import threading
    from multiprocessing.connection import wait

    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="qoq-exit-with-parent", daemon=True).start()


def _worker_init(task: str) -> None:
    global _WORKER_ENV
    _exit_with_parent()
    import torch

    torch.set_num_threads(1)
    from .env import make_env

    _WORKER_ENV = make_env(task)


def _worker_run(checkpoint: str, init_seeds: list[int], horizon: int | None, record: bool) -> RolloutResult:
    from qoq.indexer.policies import load_checkpoint

    return rollout(load_checkpoint(checkpoint), _WORKER_ENV, init_seeds, progress=False, record=record, horizon=horizon)


class RolloutPool:
    """Rollouts of a checkpointed policy spread over worker processes (each keeps one env).

    Results are merged in the order of ``init_seeds``, identical to a sequential :func:`rollout`."""

    def __init__(self, workers: int = 2, task: str = "can") -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = workers
        self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                                         initargs=(task,))

    def run(self, checkpoint: str, init_seeds: list[int], horizon: int | None = None, record: bool = False,
            progress: bool = True, desc: str = "rollouts") -> RolloutResult:
        import time
        from concurrent.futures import wait

        from tqdm.auto import tqdm

        t0 = time.perf_counter()
        chunks = [list(init_seeds[i:: self.workers * 4]) for i in range(self.workers * 4)]
        chunks = [c for c in chunks if c]
        futures = [self._pool.submit(_worker_run, str(checkpoint), c, horizon, record) for c in chunks]
        parts = {}
        for f in tqdm(futures, desc=desc, disable=not progress, unit="chunk"):
            while not wait([f], timeout=0.5).done:  # (timed: a Ctrl-C / SIGTERM the kernel hands to another
                pass                                  #  thread waited for the chunk)
            r = f.result()
            for k, s in enumerate(r.init_seeds):
                parts[s] = (r.success[k], r.steps[k], r.trajectories[k] if record else None)
        seeds = list(map(int, init_seeds))
        out = RolloutResult(seeds, [parts[s][0] for s in seeds], [parts[s][1] for s in seeds],
                            [parts[s][2] for s in seeds] if record else [])
        out.wall_time_s = time.perf_counter() - t0
        return out

    def close(self, abort: bool = False) -> None:
        """Stop the workers: after the chunks under way, or with ``abort`` (an error, Ctrl-C, SIGTERM) at once --
        a stop waited for every chunk already handed to a worker (tens of seconds of rollouts)."""
        if abort:
            for proc in list((getattr(self._pool, "_processes", None) or {}).values()):
                proc.terminate()
        self._pool.shutdown(cancel_futures=True)
