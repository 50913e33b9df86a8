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

from contextlib import contextmanager
from typing import Iterator, Sequence

import torch
from torch import nn


@contextmanager
def grads_on(params: Sequence[torch.Tensor]) -> Iterator[None]:
    """``requires_grad`` on for ``params`` -- the floating-point ones: torch refuses it on an integer
    tensor (a step counter kept as a parameter) -- and autograd on (a factory may have turned it off
    globally) while the block runs; then both as they were."""
    params = [p for p in params if p.is_floating_point() or p.is_complex()]
    flags = [p.requires_grad for p in params]
    try:
        for p in params:
            p.requires_grad_(True)
        with torch.enable_grad():
            yield
    finally:
        for p, f in zip(params, flags):
            p.requires_grad_(f)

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


class InputModified(RuntimeError):
    """A selected layer's input was changed in place after the layer used it: the recorded input is no
    longer the one its weight gradient is the product with (use another path)."""


class GradSampler:
    def __init__(self, policy: nn.Module, names: Sequence[str], owners: dict[str, tuple[nn.Module, str]]) -> None:
        self.policy = policy
        self.names = list(names)
        self.owners = owners
        self.modules = list({id(m): m for m, _ in owners.values()}.values())
        self._indexed: tuple[int, list] | None = None  # (id of projector, [(module, names, folded index)])
        # the policy changes a selected layer's output in place (an inplace Hardtanh, ``y[:, A:].clamp_()``):
        # the gradient w.r.t. the recorded output is then w.r.t. the changed values (zero where a clamp bit
        # was lost), so once seen, every layer hands the rest of the forward a copy of its output
        self.copy_outputs = False

    def capture(self, obs: torch.Tensor, action: torch.Tensor) -> dict[int, list[tuple[torch.Tensor, torch.Tensor]]]:
        """One batched forward/backward; returns each module's (input, output-gradient) per call.

        The backward asks for the gradients of the modules' outputs only (``autograd.grad`` with the
        outputs as inputs), so the batch-summed parameter gradients, which nothing uses, are never
        computed. An output changed in place later in the forward is seen by its version counter and
        the batch is captured again with :attr:`copy_outputs` on; an input changed in place raises
        :class:`InputModified`."""
        records = self._capture(obs, action)
        if records is None:
            self.copy_outputs = True
            records = self._capture(obs, action)
            if records is None:  # (cannot be: the copies are what the rest of the forward changes)
                raise InputModified("a selected layer's output is changed in place even when copied")
        return records

    def _capture(self, obs: torch.Tensor, action: torch.Tensor) -> dict[int, list[tuple[torch.Tensor, torch.Tensor]]] | None:
        records: dict[int, list[tuple[torch.Tensor, torch.Tensor]]] = {id(m): [] for m in self.modules}
        calls: list[tuple[int, torch.Tensor, torch.Tensor, int, int]] = []  # (module id, input, output, versions)
        copy = self.copy_outputs

        def fwd_hook(mod, inputs, output):
            if output.requires_grad:  # an output outside the loss's graph has no gradient to record
                x = inputs[0].detach()  # (shares the version counter: an in-place change later shows)
                calls.append((id(mod), x, output, x._version, output._version))
                if copy:
                    return output.clone()
            return None

        handles = [m.register_forward_hook(fwd_hook) for m in self.modules]
        try:
            with grads_on([getattr(*self.owners[n]) for n in self.names]):
                loss = self.policy.per_sample_loss(obs, action).sum()
                if any(x._version != vx for _, x, _, vx, _ in calls):
                    raise InputModified("a selected layer's input is changed in place after the layer used it")
                if any(o._version != vo for _, _, o, _, vo in calls):
                    return None
                grads = torch.autograd.grad(loss, [o for _, _, o, _, _ in calls], allow_unused=True) if calls else ()
        finally:
            for h in handles:
                h.remove()
        for (key, x, *_), g in zip(calls, grads):
            if g is not None:
                records[key].append((x, g.detach()))
        return records

    def block(self, records: dict, name: str, b: int, lo: int, hi: int) -> torch.Tensor:
        """Per-pair gradients of parameter ``name`` for batch rows ``lo:hi``: ``[hi - lo, *shape]``."""
        mod, attr = self.owners[name]
        return self.group_block(records, mod, [name], b, lo, hi).reshape(hi - lo, *getattr(mod, attr).shape)

    def __call__(self, obs: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        records = self.capture(obs, action)
        b = obs.shape[0]
        return {n: self.block(records, n, b, 0, b) for n in self.names}

    def groups(self) -> list[tuple[nn.Module, list[str]]]:
        """The selected parameters grouped by owning module, in first-selected order: a Linear's
        weight and bias (or a LayerNorm's) form one block of gradient coordinates, so each module
        costs one product and one scatter instead of two of each."""
        out: dict[int, tuple[nn.Module, list[str]]] = {}
        for n in self.names:
            mod, _ = self.owners[n]
            out.setdefault(id(mod), (mod, []))[1].append(n)
        return list(out.values())

    def group_block(self, records: dict, mod: nn.Module, names: Sequence[str], b: int, lo: int, hi: int) -> torch.Tensor:
        """Per-pair gradients of one module's selected parameters, rows ``lo:hi``: ``[hi - lo, n]``
        with coordinates laid out as :meth:`group_index` says (one parameter: its own row-major order;
        a Linear's weight + bias: ``[o, i + 1]`` row-major, bias last in each row; a LayerNorm's two
        vectors one after the other, in ``names`` order)."""
        attrs = [self.owners[n][1] for n in names]
        total = None
        for x, g in records[id(mod)]:
            x3 = x.reshape(b, -1, x.shape[-1])[lo:hi]
            g3 = g.reshape(b, -1, g.shape[-1])[lo:hi]
            if isinstance(mod, nn.Linear):  # weight: g^T x; bias: g^T 1; both: [g^T x, g^T 1] in one product
                if "weight" not in attrs:
                    part = g3.sum(1)
                else:
                    if "bias" in attrs:
                        x3 = torch.cat([x3, x3.new_ones(x3.shape[:-1] + (1,))], dim=-1)
                    part = torch.bmm(g3.transpose(1, 2), x3)
            else:  # LayerNorm: weight sum(g * x_hat), bias sum(g)
                xh = nn.functional.layer_norm(x3, mod.normalized_shape, eps=mod.eps) if "weight" in attrs else None
                part = torch.stack([(g3 * xh).sum(1) if a == "weight" else g3.sum(1) for a in attrs], dim=1)
            total = part if total is None else total + part
        if total is None:  # module unused by the loss
            w = mod.weight
            return torch.zeros((hi - lo, sum(getattr(mod, a).numel() for a in attrs)), dtype=w.dtype, device=w.device)
        return total.reshape(hi - lo, -1)

    def group_index(self, projector, mod: nn.Module, names: Sequence[str]) -> torch.Tensor:
        """The OPORP (bin, sign) index of :meth:`group_block`'s coordinates."""
        if len(names) == 1:
            return projector.folded_index(names[0])
        if isinstance(mod, nn.Linear):
            by_attr = {self.owners[n][1]: projector.folded_index(n) for n in names}
            return torch.cat([by_attr["weight"].reshape(mod.out_features, mod.in_features),
                              by_attr["bias"].reshape(-1, 1)], dim=1).reshape(-1)
        return torch.cat([projector.folded_index(n).reshape(-1) for n in names])

    def project(self, obs: torch.Tensor, action: torch.Tensor, projector, cache_bytes: int = 4 << 20) -> torch.Tensor:
        """OPORP sketch ``[B, k]`` of each pair's (unnormalised) gradient without materialising the
        batch's gradients: each module's block is formed a few pairs at a time (about ``cache_bytes``)
        and scattered into the sketch while it is still in cache. No gradient norm is taken: OPORP is
        linear, so normalising the sketch alone gives ``P(g/|g|) / |P(g/|g|)|``: the normalised
        gradient of the paper's eq. 5, sketched and normalised again (OPORP's normalised estimator)."""
        key = id(projector)
        if self._indexed is None or self._indexed[0] != key:
            self._indexed = (key, [(m, ns, self.group_index(projector, m, ns)) for m, ns in self.groups()])
        records = self.capture(obs, action)
        b = obs.shape[0]
        acc = projector.accumulator(b, obs.dtype, obs.device)
        for mod, names, index in self._indexed[1]:
            step = max(1, cache_bytes // (4 * index.numel()))
            for lo in range(0, b, step):
                hi = min(b, lo + step)
                projector.add_folded(acc[lo:hi], index, self.group_block(records, mod, names, b, lo, hi))
        return projector.finish(acc)
