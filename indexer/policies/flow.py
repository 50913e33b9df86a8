"""Flow-matching action head (rectified flow), as in GR00T-style policies.

Training draws fresh (t, noise) per pair. For scoring, ``per_sample_loss`` averages the
flow-matching loss over ``n_draws`` fixed draws taken from a seeded generator and held as
buffers: the same draws for every pair, so a pair's loss -- and its gradient -- does not depend
on the batch it is scored in and scores are deterministic."""
from __future__ import annotations

import torch
from torch import nn

from .base import QoQPolicy


class FlowMatchingPolicy(QoQPolicy):
    name = "flow"
    loss_kind = "flow_matching"

    def __init__(self, obs_dim: int, action_dim: int, history: int = 1, hidden: int = 256,
                 n_draws: int = 8, draw_seed: int = 0, ode_steps: int = 10) -> None:
        super().__init__(obs_dim, action_dim, history)
        self.hidden, self.n_draws, self.draw_seed, self.ode_steps = hidden, n_draws, draw_seed, ode_steps
        self.encoder = nn.Linear(obs_dim * history, hidden)
        self.action_head = nn.Sequential(
            nn.Linear(hidden + action_dim + 1, hidden), nn.SiLU(),
            nn.Linear(hidden, hidden), nn.SiLU(),
            nn.Linear(hidden, action_dim),
        )
        g = torch.Generator().manual_seed(draw_seed)
        self.register_buffer("draw_t", torch.rand(n_draws, generator=g))
        self.register_buffer("draw_noise", torch.randn(n_draws, action_dim, generator=g))

    def init_kwargs(self) -> dict:
        return dict(obs_dim=self.obs_dim, action_dim=self.action_dim, history=self.history,
                    hidden=self.hidden, n_draws=self.n_draws, draw_seed=self.draw_seed,
                    ode_steps=self.ode_steps)

    def _cond(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.encoder(self.obs_norm(obs).flatten(-2)))

    def _velocity(self, h: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.action_head(torch.cat([h, x, t[..., None]], dim=-1))

    def _fm_loss(self, h: torch.Tensor, a: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        x_t = t[..., None] * a + (1 - t[..., None]) * noise
        return ((self._velocity(h, x_t, t) - (a - noise)) ** 2).sum(-1)

    def per_sample_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h, a = self._cond(obs), self.act_norm(action)
        b, k = h.shape[0], self.n_draws
        losses = self._fm_loss(
            h[:, None].expand(b, k, -1), a[:, None].expand(b, k, -1),
            self.draw_t[None].expand(b, k), self.draw_noise[None].expand(b, k, -1),
        )
        return losses.mean(1)

    def training_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h, a = self._cond(obs), self.act_norm(action)
        return self._fm_loss(h, a, torch.rand(a.shape[0], device=a.device), torch.randn_like(a))

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        h = self._cond(obs)
        x = torch.zeros(h.shape[0], self.action_dim, device=h.device)
        for i in range(self.ode_steps):
            t = torch.full((h.shape[0],), i / self.ode_steps, device=h.device)
            x = x + self._velocity(h, x, t) / self.ode_steps
        return self.act_norm.inverse(x)
