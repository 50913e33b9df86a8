"""Gaussian MLP policy over a (flattened) observation window."""
from __future__ import annotations

import torch
from torch import nn

from .base import GaussianHead, QoQPolicy, gaussian_nll


class GaussianMLP(QoQPolicy):
    name = "mlp"

    def __init__(self, obs_dim: int, action_dim: int, history: int = 1, hidden: int = 256, depth: int = 2) -> None:
        super().__init__(obs_dim, action_dim, history)
        self.hidden, self.depth = hidden, depth
        self.encoder = nn.Linear(obs_dim * history, hidden)
        self.trunk = nn.Sequential(*[m for _ in range(depth) for m in (nn.Linear(hidden, hidden), nn.ReLU())])
        self.head = GaussianHead(hidden, action_dim)

    def init_kwargs(self) -> dict:
        return dict(obs_dim=self.obs_dim, action_dim=self.action_dim, history=self.history,
                    hidden=self.hidden, depth=self.depth)

    def _dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.obs_norm(obs).flatten(-2)
        return self.head(self.trunk(torch.relu(self.encoder(x))))

    def per_sample_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mu, log_std = self._dist(obs)
        return gaussian_nll(mu, log_std, self.act_norm(action))

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act_norm.inverse(self._dist(obs)[0])
