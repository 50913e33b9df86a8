"""A policy for tests/test_ray_rank.py: the built-in MLP, but a pair holding an observation above 50 ends
the Ray worker that scores it (a file FAULT beside the checkpoint says ``exit``), raises MemoryError
(``memory``) or has a constant loss, so no gradient (``zero``). (A file, not an environment variable: Ray's workers keep the environment of its start.)"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from qoq.indexer.policies import load_policy


def _in_ray_worker() -> bool:
    try:
        import ray

        return ray.is_initialized() and ray.get_runtime_context().worker.mode == ray.WORKER_MODE
    except Exception:  # noqa: BLE001
        return False


class Faulty(torch.nn.Module):
    def __init__(self, inner: torch.nn.Module, flag: Path) -> None:
        super().__init__()
        self.inner, self.flag = inner, flag
        self.history, self.loss_kind = getattr(inner, "history", 1), "faulty_" + inner.loss_kind
        self.obs_dim, self.action_dim = inner.obs_dim, inner.action_dim

    def per_sample_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        hit = (obs.abs() > 50).flatten(1).any(1)
        fault = self.flag.read_text().strip() if self.flag.exists() else ""
        if fault == "exit" and bool(hit.any()) and _in_ray_worker():
            os._exit(1)
        if fault == "memory" and bool(hit.any()) and _in_ray_worker():
            raise MemoryError("injected")  # (QoQ lets a policy's out-of-memory error through as it is)
        if fault == "zero":
            return torch.where(hit, torch.zeros((), dtype=obs.dtype), self.inner.per_sample_loss(obs, action))
        return self.inner.per_sample_loss(obs, action)


def load(path: str) -> Faulty:
    return Faulty(load_policy("mlp", path), Path(path).resolve().parent / "FAULT")
