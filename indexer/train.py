"""Behaviour-cloning training of the built-in policies on a list of trajectories."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from .errors import InvalidInput
from .history import windows
from .policies.base import QoQPolicy
from .trajectory import Trajectory, check_trainable, validate_all


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0


@dataclass
class TrainResult:
    losses: list[float] = field(default_factory=list)

    @property
    def first(self) -> float:
        return float(np.mean(self.losses[: max(1, len(self.losses) // 20)]))

    @property
    def last(self) -> float:
        return float(np.mean(self.losses[-max(1, len(self.losses) // 20):]))


def train_policy(policy: QoQPolicy, trajectories: Sequence[Trajectory], cfg: TrainConfig = TrainConfig(),
                 progress: bool = True, device: str | None = None,
                 pair_masks: Sequence[np.ndarray] | None = None, desc: str | None = None) -> TrainResult:
    """Fit the normalisers on the data, then minimise the mean BC loss with AdamW + cosine decay.

    ``pair_masks`` (one boolean array per trajectory) trains on a subset of pairs -- pair-wise
    curation -- while observation windows still come from the whole trajectory."""
    trajectories = list(trajectories)
    validate_all(trajectories, policy.obs_dim, policy.action_dim)
    keep = None
    if pair_masks is not None:
        keep = np.concatenate([np.asarray(m, dtype=bool) for m in pair_masks])
        if len(keep) != sum(len(t) for t in trajectories):
            raise ValueError(f"pair masks cover {len(keep)} pairs, trajectories hold {sum(len(t) for t in trajectories)}")
    check_trainable(trajectories, keep)  # (finite float32 values near its end overflow in the normaliser)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    obs = np.concatenate([windows(t.obs, policy.history, t.context) for t in trajectories])
    act = np.concatenate([t.action for t in trajectories])
    if keep is not None:
        obs, act = obs[keep], act[keep]
    if len(act) == 0:
        raise ValueError("no training pairs")
    policy.fit_normalizers(obs[:, -1], act)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    policy.to(dev).train()
    obs_t, act_t = torch.from_numpy(obs).to(dev), torch.from_numpy(act).to(dev)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(1.0, s / max(1, cfg.steps)))))
    loss_fn = getattr(policy, "training_loss", policy.per_sample_loss)
    result = TrainResult()
    steps = range(cfg.steps)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=desc or f"train {policy.name}", unit="step")
    for _ in steps:
        idx = torch.from_numpy(rng.integers(0, len(obs), size=min(cfg.batch_size, len(obs)))).to(dev)
        loss = loss_fn(obs_t[idx], act_t[idx]).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        sched.step()
        result.losses.append(loss.item())
        if not math.isfinite(result.losses[-1]):  # the weights are NaN from here on: a checkpoint would be garbage
            raise InvalidInput(f"training diverged: the loss became {result.losses[-1]} at step "
                               f"{len(result.losses)} of {cfg.steps} (lower the learning rate, --lr {cfg.lr:g})")
        if progress and len(result.losses) % 50 == 0:
            steps.set_postfix(loss=f"{np.mean(result.losses[-50:]):.3f}", refresh=False)  # (drawn at the next redraw)
    policy.eval()
    return result
