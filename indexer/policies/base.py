"""The policy contract and what the built-ins share.

A QoQ policy is a ``torch.nn.Module`` with

* ``per_sample_loss(obs, action) -> Tensor[B]``: one loss per pair, no reduction. ``obs`` is
  ``[B, H, D]`` (H = ``history``, the observation window), ``action`` is ``[B, A]``, both raw
  (environment units): the policy owns its normalisation.
* ``history: int`` (default 1 when absent) and ``loss_kind: str`` (e.g. ``gaussian_nll``).
* optionally ``act(obs) -> Tensor[B, A]``, a deterministic action, for rollouts.
* optionally ``default_layers() -> list[str]``, glob patterns of the parameters whose gradients
  QoQ uses when the user names none.

The loss must be a pure function of (parameters, obs, action) -- no dropout, no fresh random
draws -- so that scores are deterministic and the per-pair gradient can be vmapped.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn


class Normalizer(nn.Module):
    """Per-dimension affine normalisation held as buffers (never part of the gradient)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: np.ndarray) -> None:
        x = torch.as_tensor(np.asarray(x, dtype=np.float32))
        self.mean.copy_(x.mean(0))
        self.std.copy_((x.std(0) if len(x) > 1 else torch.zeros_like(x[0])).clamp_min(1e-3))  # (one row: NaN)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


class QoQPolicy(nn.Module):
    """Base of the built-in policies: normalisers, the history length and a config for checkpoints."""

    name: str = ""
    loss_kind: str = "gaussian_nll"

    def __init__(self, obs_dim: int, action_dim: int, history: int = 1) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.history = history
        self.obs_norm = Normalizer(obs_dim)
        self.act_norm = Normalizer(action_dim)

    def init_kwargs(self) -> dict:
        """Constructor arguments, saved in the checkpoint so the policy can be rebuilt."""
        raise NotImplementedError

    def fit_normalizers(self, obs: np.ndarray, action: np.ndarray) -> None:
        self.obs_norm.fit(obs)
        self.act_norm.fit(action)

    def default_layers(self) -> list[str]:
        """All parameters except the input encoder."""
        return [n for n, _ in self.named_parameters() if not n.startswith("encoder.")]

    def per_sample_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


def gaussian_nll(mu: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of ``target`` under a diagonal Gaussian, summed over the last dim."""
    z = (target - mu) * torch.exp(-log_std)
    return (0.5 * z * z + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)


class GaussianHead(nn.Module):
    """Features -> (mean, log std) of a diagonal Gaussian over normalised actions."""

    def __init__(self, features: int, action_dim: int) -> None:
        super().__init__()
        self.out = nn.Linear(features, 2 * action_dim)
        self.action_dim = action_dim

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = self.out(h)
        mu, log_std = y[..., : self.action_dim], y[..., self.action_dim :]
        return mu, log_std.clamp(-5.0, 2.0)
