"""Gaussian Transformer policy: two self-attention blocks over a short observation history
(the paper's simulation policy, with a linear state encoder in place of the ResNet).

Attention is written out with plain matmuls so ``torch.func.vmap(grad(...))`` handles it."""
from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import InvalidInput
from .base import GaussianHead, QoQPolicy, gaussian_nll


class Block(nn.Module):
    def __init__(self, d_model: int, heads: int, ff: int) -> None:
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.ln2 = nn.LayerNorm(d_model)
        self.ff1 = nn.Linear(d_model, ff)
        self.ff2 = nn.Linear(ff, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(d // self.heads), dim=-1)
        x = x + self.proj((att @ v).transpose(1, 2).reshape(b, t, d))
        return x + self.ff2(torch.nn.functional.gelu(self.ff1(self.ln2(x))))


class GaussianTransformer(QoQPolicy):
    name = "transformer"

    def __init__(self, obs_dim: int, action_dim: int, history: int = 8, d_model: int = 256,
                 heads: int = 4, ff: int | None = None, n_blocks: int = 2) -> None:
        """``ff``: the blocks' feed-forward width, by default 4 x ``d_model`` (it was 1024 whatever the width,
        so ``qoq train --width 128`` and ``qoq eval paper --width 128`` built different policies)."""
        ff = 4 * d_model if ff is None else ff
        if heads < 1 or d_model % heads:
            raise InvalidInput(f"the transformer's width (d_model, --width) {d_model} must be a multiple of its "
                               f"{heads} attention heads")
        super().__init__(obs_dim, action_dim, history)
        self.d_model, self.heads, self.ff, self.n_blocks = d_model, heads, ff, n_blocks
        self.encoder = nn.Linear(obs_dim, d_model)
        self.pos = nn.Parameter(torch.zeros(history, d_model))
        self.blocks = nn.ModuleList([Block(d_model, heads, ff) for _ in range(n_blocks)])
        self.ln_f = nn.LayerNorm(d_model)
        self.head = GaussianHead(d_model, action_dim)
        nn.init.normal_(self.pos, std=0.02)

    def init_kwargs(self) -> dict:
        return dict(obs_dim=self.obs_dim, action_dim=self.action_dim, history=self.history,
                    d_model=self.d_model, heads=self.heads, ff=self.ff, n_blocks=self.n_blocks)

    def default_layers(self) -> list[str]:
        """The Transformer blocks, the final LayerNorm and the action head; not the input encoder or the
        positional embedding. (The paper takes the blocks' gradients alone, Sec. V-A: ``--layers
        'blocks.*'``; ``qoq eval paper`` runs both in its layer ablation.)"""
        return ["blocks.*", "ln_f.*", "head.*"]

    def _dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.encoder(self.obs_norm(obs)) + self.pos
        for blk in self.blocks:
            x = blk(x)
        return self.head(self.ln_f(x[:, -1]))

    def per_sample_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mu, log_std = self._dist(obs)
        return gaussian_nll(mu, log_std, self.act_norm(action))

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.act_norm.inverse(self._dist(obs)[0])
