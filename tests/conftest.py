"""Shared fixtures: small synthetic archives and tiny trained policies, built fast on CPU."""
from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch

from qoq.indexer.trajectory import Trajectory

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


def synthetic_trajectories(n: int, good: bool | None = None, t: int = 24, obs_dim: int = 5, act_dim: int = 2,
                           seed: int = 0, prefix: str = "demo") -> list[Trajectory]:
    """Good demos act a = W o, bad ones a = -W o (plus noise); alternating labels when ``good`` is None."""
    rng = np.random.default_rng(seed)
    w = np.linspace(-1, 1, obs_dim * act_dim).reshape(obs_dim, act_dim)
    out = []
    for i in range(n):
        g = (i % 2 == 0) if good is None else good
        o = rng.normal(size=(t, obs_dim))
        a = (o @ w) * (1 if g else -1) + 0.05 * rng.normal(size=(t, act_dim))
        out.append(Trajectory(f"{prefix}_{i}", o, a, g))
    return out


LINEAR_POLICY = textwrap.dedent("""
    import torch
    from torch import nn

    class Linear(nn.Module):
        history = 1
        loss_kind = "mse"

        def __init__(self):
            super().__init__()
            self.net = nn.Linear(5, 2)

        def per_sample_loss(self, obs, action):
            return ((self.net(obs[:, -1]) - action) ** 2).sum(-1)

    def make(checkpoint_path):
        torch.manual_seed(0)
        return Linear()
""")  # a policy of one's own (``module:make``): obs dim 5, action dim 2, 12 gradient parameters


@pytest.fixture
def trajectories() -> list[Trajectory]:
    return synthetic_trajectories(8)
