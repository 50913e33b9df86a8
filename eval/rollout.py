"""Closed-loop evaluation of a policy in the Can env (success rate; optionally recorded rollouts).

Policy duck type (provided by the engine)::

    policy.history: int                                  # observation window H >= 1
    policy.act(obs_window: Tensor[B, H, 23]) -> Tensor[B, 7]   # deterministic action, env units

The window holds the last H observations of the episode, the first one repeated before step 0.
"""
from __future__ import annotations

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
        return float(np.mean(self.success)) if self.success else 0.0


def rollout(
    policy: Policy,
    env: CanEnv,
    init_seeds: list[int],
    progress: bool = True,
    record: bool = False,
    horizon: int | None = None,
    stop_on_success: bool = True,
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
    horizon = int(horizon or env.horizon)
    hist = max(1, int(getattr(policy, "history", 1)))
    result = RolloutResult(list(map(int, init_seeds)), [], [])
    for seed in tqdm(result.init_seeds, desc="rollouts", disable=not progress):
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
            if (success and stop_on_success) or done:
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
