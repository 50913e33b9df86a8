"""Per-pair gradients of Linear and LayerNorm parameters from one batched backward pass.

A Linear layer's per-pair weight gradient is the outer product of its output gradient and its
input, summed over any sequence dims: ``einsum('b...o,b...i->boi', dy, x)``. One ordinary forward
and backward of ``per_sample_loss(...).sum()`` therefore yields every pair's gradient (the
Opacus / "grad-sample" technique), far cheaper than tracing a per-pair graph. LayerNorm's affine
parameters get ``sum(dy * x_hat)`` and ``sum(dy)``.

This is exact when pair i's loss depends on batch row i only (true for the built-ins and any
policy without cross-batch ops in the loss). :class:`~qoq.indexer.featurize.Featurizer` checks
it against vmap on the first batch and falls back when a policy breaks that assumption.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

SUPPORTED = (nn.Linear, nn.LayerNorm)


def supported_modules(policy: nn.Module, names: Sequence[str]) -> dict[str, tuple[nn.Module, str]] | None:
    """Map each selected parameter name to (owning module, attr) if all are supported, else None."""
    owners: dict[str, tuple[nn.Module, str]] = {}
    modules = dict(policy.named_modules())
    for n in names:
        mod_name, _, attr = n.rpartition(".")
        mod = modules.get(mod_name)
        if not isinstance(mod, SUPPORTED) or attr not in ("weight", "bias"):
            return None
        if isinstance(mod, nn.LayerNorm) and not mod.elementwise_affine:
            return None
        owners[n] = (mod, attr)
    return owners


class GradSampler:
    def __init__(self, policy: nn.Module, names: Sequence[str], owners: dict[str, tuple[nn.Module, str]]) -> None:
        self.policy = policy
        self.names = list(names)
        self.owners = owners
        self.modules = list({id(m): m for m, _ in owners.values()}.values())

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        records: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {id(m): [] for m in self.modules}
        pending: dict[int, list[torch.Tensor]] = {id(m): [] for m in self.modules}
        handles = []

        def fwd_hook(mod, inputs, output):
            x = inputs[0].detach()
            key = id(mod)
            pending[key].append(x)

            def grad_hook(g, key=key, x=x):
                records[key].append((x, g.detach()))

            output.register_hook(grad_hook)

        for m in self.modules:
            handles.append(m.register_forward_hook(fwd_hook))
        params = [self.owners[n][0].weight if self.owners[n][1] == "weight" else self.owners[n][0].bias for n in self.names]
        flags = [p.requires_grad for p in params]
        try:
            for p in params:
                p.requires_grad_(True)
            with torch.enable_grad():
                loss = self.policy.per_sample_loss(obs, action).sum()
                torch.autograd.grad(loss, params, allow_unused=True)
        finally:
            for h in handles:
                h.remove()
            for p, f in zip(params, flags):
                p.requires_grad_(f)
        out: dict[str, torch.Tensor] = {}
        b = obs.shape[0]
        for n in self.names:
            mod, attr = self.owners[n]
            total = None
            for x, g in records[id(mod)]:
                x3, g3 = x.reshape(b, -1, x.shape[-1]), g.reshape(b, -1, g.shape[-1])
                if isinstance(mod, nn.Linear):
                    part = torch.bmm(g3.transpose(1, 2), x3) if attr == "weight" else g3.sum(1)
                else:  # LayerNorm
                    if attr == "weight":
                        xh = nn.functional.layer_norm(x3, mod.normalized_shape, eps=mod.eps)
                        part = (g3 * xh).sum(1)
                    else:
                        part = g3.sum(1)
                total = part if total is None else total + part
            if total is None:  # parameter unused by the loss
                p = getattr(mod, attr)
                total = torch.zeros((b, *p.shape), dtype=p.dtype, device=p.device)
            out[n] = total.reshape(b, *getattr(mod, attr).shape)
        return out
