"""Per-pair gradient features: g = grad / |grad| of ``per_sample_loss`` w.r.t. selected
parameters, OPORP-projected to k bins and normalised again (or left exact when k is None).

The gradient is that of the *loss* (negative log-likelihood / flow-matching loss), i.e. minus the
gradient of the log-likelihood in the paper's eq. 5. Both the training and the validation side
carry the same sign, so every inner product -- and so every QoQ score -- is unchanged.

Three paths, fastest first: a grad-sampler that gets every pair's Linear/LayerNorm gradient from
one batched backward (``grad_sample.py``, checked against vmap on the first batch);
``torch.func.vmap(grad(...))`` for any other parameters; and a per-pair autograd loop for modules
vmap cannot trace (detected once, with a warning).
"""
from __future__ import annotations

import contextlib
import copy
import fnmatch
import hashlib
import json
import logging
import os
import traceback
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import torch
from torch import nn
from torch.func import functional_call, grad, vmap

from .config import FeaturizerConfig, ProjectorConfig
from .errors import InvalidInput
from .grad_sample import GradSampler, InputModified, grads_on, supported_modules
from .oporp import OPORP
from .policies.registry import history_of, loss_kind_of

log = logging.getLogger(__name__)


def select_parameters(module: nn.Module, patterns: Sequence[str], every: bool = False) -> list[str]:
    """Names of parameters matching any glob in ``patterns`` (``'*'`` = all), in module order. With
    ``every`` (patterns a user typed: :meth:`Engine.create`) each pattern must match one -- a mistyped one
    beside others was dropped without a word and recorded as used; a policy's own ``default_layers()`` and
    the patterns an existing index recorded may name optional parts."""
    names = [n for n, _ in module.named_parameters()]
    chosen = [n for n in names if any(fnmatch.fnmatchcase(n, pat) for pat in patterns)]
    if not chosen:
        raise InvalidInput(f"layer patterns {list(patterns)} match no parameter; parameters are e.g. {names[:8]}"
                           f"{_module_hint(patterns, names)}")
    idle = [pat for pat in patterns if not any(fnmatch.fnmatchcase(n, pat) for n in names)] if every else []
    if idle:
        raise InvalidInput(f"layer pattern{'s' if len(idle) > 1 else ''} {idle} match{'' if len(idle) > 1 else 'es'} "
                           f"no parameter (the others match {len(chosen)}); parameters are e.g. {names[:8]}"
                           f"{_module_hint(idle, names)}")
    return chosen


def _module_hint(patterns: Sequence[str], names: Sequence[str]) -> str:
    """``--layers trunk`` names a module: its parameters are ``trunk.*``."""
    mods = [p for p in patterns if any(n.startswith(p + ".") for n in names)]
    return f" ({', '.join(mods)} {'are modules' if len(mods) > 1 else 'is a module'}: pass " \
           f"{' '.join(repr(m + '.*') for m in mods)})" if mods else ""


INPUT_ENCODER_PREFIXES = ("encoder.", "obs_encoder.", "vision")


def default_layers(policy: nn.Module, frozen: frozenset[str] = frozenset()) -> list[str]:
    """The policy's ``default_layers()`` globs, else every parameter but those of an input encoder
    (names starting with ``encoder.``, ``obs_encoder.`` or ``vision``) and those the policy froze
    (``requires_grad=False`` when it was loaded: ``frozen``; a frozen backbone was taken in full)."""
    fn = getattr(policy, "default_layers", None)
    if callable(fn):
        got = fn()
        if isinstance(got, str):  # one glob: list() of it would be its characters, '*' among them
            return [got]
        if not all(isinstance(g, str) for g in got):
            raise InvalidInput(f"{type(policy).__name__}.default_layers() must return glob strings, got {got!r}")
        return list(got)
    names = [n for n, _ in policy.named_parameters() if not n.startswith(INPUT_ENCODER_PREFIXES)]
    trained = [n for n in names if n not in frozen]
    return trained or names  # (all frozen, as an inference-only load may leave them: their gradients still exist)


def gradient_params(policy: nn.Module, layers: Sequence[str] | None = None) -> int:
    """How many parameters ``layers`` (default: the policy's :func:`default_layers`) select: the gradient's
    dimension, which OPORP's k should not pass."""
    params = dict(policy.named_parameters())
    return sum(params[n].numel() for n in select_parameters(policy, layers or default_layers(policy)))


def check_proj_dim(k: int | None, d: int, flag: str = "--proj-dim") -> None:
    """InvalidInput for a k over the gradient's ``d`` coordinates, before any work (bins past d stay empty; a
    k of 1e9 ended in an 808 GiB allocation)."""
    if k is not None and k > d:
        raise InvalidInput(f"{flag} {k} exceeds the {d} gradient parameters of the chosen layers: bins past {d} "
                           f"stay empty; use 'none' (the exact gradients, dim {d}) or a k of at most {d}")


class Featurizer:
    """Turns (observation window, action) pairs into unit-norm gradient vectors. It works on a copy of
    ``policy`` (put in eval mode, on ``device``, its parameters' ``requires_grad`` off), so the caller's module
    is left as it was -- it could not be trained on after, and a second Featurizer took its frozen backbone.
    The copy costs the module's memory once more (on its device); ``copy_policy=False`` featurizes it in place
    (what :class:`~qoq.indexer.engine.Engine` does with the policy it loads; a module that cannot be copied is
    featurized in place too, with a warning). A module featurized in place remembers which parameters were
    frozen before (``_qoq_frozen``), so a second Featurizer on it picks the same default layers."""

    def __init__(self, policy: nn.Module, layers: Sequence[str] | None = None, projector: ProjectorConfig = ProjectorConfig(),
                 checkpoint_digest: str = "", policy_name: str = "custom", batch_size: int = 64,
                 device: str | torch.device | None = None, copy_policy: bool = True) -> None:
        if device is not None and torch.device(device).type == "cuda" and not torch.cuda.is_available():
            raise InvalidInput(f"device {device!r}: this torch has no CUDA device (torch.cuda.is_available() is "
                               "False); leave device out to use CUDA when there is one")
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        # which parameters the caller froze: kept on a module that was featurized in place before (a factory
        # that returns a cached module), whose flags are all off by then
        frozen = getattr(policy, "_qoq_frozen", None)
        if frozen is None:
            frozen = frozenset(n for n, p in policy.named_parameters() if not p.requires_grad)
        if copy_policy:
            try:
                policy = copy.deepcopy(policy)
            except (TypeError, RuntimeError) as e:  # (weight_norm, a computed tensor, an open file, a lock)
                log.warning("policy %s cannot be copied (%s): featurizing it in place -- it is left in eval mode "
                            "with requires_grad off (copy_policy=False says this is meant)", type(policy).__name__, e)
        self.policy = policy.to(self.device).eval()
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self.policy._qoq_frozen = frozen
        patterns = tuple(layers) if layers else tuple(default_layers(policy, frozen))
        self.param_names = select_parameters(self.policy, patterns)
        self.history = history_of(policy)
        self.batch_size = batch_size
        params = dict(self.policy.named_parameters())
        self._selected = {n: params[n].detach() for n in self.param_names}
        self.dtype = next((p.dtype for p in self._selected.values() if p.is_floating_point()), torch.float32)
        self._frozen = {n: p.detach() for n, p in params.items() if n not in self._selected}
        self._frozen.update(dict(self.policy.named_buffers()))
        self.n_params = sum(p.numel() for p in self._selected.values())
        shapes = json.dumps([[n, list(p.shape)] for n, p in self._selected.items()]).encode()
        self.config = FeaturizerConfig(policy=policy_name, checkpoint_digest=checkpoint_digest,
                                       layers=patterns, projector=projector, loss_kind=loss_kind_of(policy),
                                       history=self.history, params_digest=hashlib.sha256(shapes).hexdigest()[:16])
        k = projector.proj_dim
        sizes = [(n, p.numel()) for n, p in self._selected.items()]
        self.projector = None if k is None else OPORP(sizes, k, projector.seed, self.device, projector.binning)
        self.dim = self.n_params if k is None else k
        self._loss_module = _LossModule(self.policy)
        self._use_vmap = True
        owners = supported_modules(self.policy, self.param_names)
        self._sampler = GradSampler(self.policy, self.param_names, owners) if owners else None
        self._sampler_checked = False
        self._loss_checked = False
        self._vmapped = vmap(grad(self._single_loss), in_dims=(None, 0, 0))

    @property
    def config_hash(self) -> str:
        return self.config.config_hash()

    def _single_loss(self, selected: dict[str, torch.Tensor], obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        params = {**self._frozen, **selected}
        return functional_call(self._loss_module, {f"policy.{n}": t for n, t in params.items()}, (obs[None], action[None]))[0]

    def raw_gradients(self, obs: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per-pair gradients ``{name: Tensor[B, *shape]}`` (unnormalised).

        Fast path: the one-backward grad-sampler (Linear/LayerNorm parameters), verified against
        vmap once; then vmap of grad; then a per-pair autograd loop."""
        self._check_loss(obs, action)
        if self._sampler_ok(obs, action):
            try:
                return self._sampler(obs, action)
            except InputModified as e:
                self._sampler_off(e)
        return self._vmap_or_loop(obs, action)

    def _sampler_off(self, e: InputModified) -> None:
        log.warning("per-pair gradients from one batched backward: %s; using vmap (or, where vmap fails, a "
                    "per-pair loop)", e)
        self._sampler = None

    def _check_loss(self, obs: torch.Tensor, action: torch.Tensor) -> None:
        """Once: ``per_sample_loss`` gives one loss per pair (a batch mean, or a loss per action dim,
        failed deep inside vmap or autograd), and the same losses twice (random draws vmap cannot see:
        numpy's, or torch's on the per-pair loop's path, changed the scores from run to run)."""
        if self._loss_checked or not len(obs):
            return
        b = min(2, len(obs))
        params = list(self.policy.parameters())
        with grads_on(params):  # (all of them: a loss cut off from every one is the policy's doing, not the
            loss = self._policy_loss(obs[:b], action[:b])  # layers'; enable_grad: a loss may take gradients
            again = self._policy_loss(obs[:b], action[:b])  # itself, e.g. of an energy w.r.t. obs)
        if not isinstance(loss, torch.Tensor) or tuple(loss.shape) != (b,):
            got = tuple(loss.shape) if isinstance(loss, torch.Tensor) else type(loss).__name__
            raise InvalidInput(f"{type(self.policy).__name__}.per_sample_loss must return one loss per pair "
                               f"(Tensor[{b}] for {b} pairs), got {got}: sum over action dims, do not average "
                               "over the batch")
        if params and not loss.requires_grad:  # (it was refused as "zero gradients: choose other layers")
            raise InvalidInput(f"{type(self.policy).__name__}.per_sample_loss returns a loss with no autograd graph to "
                               "the policy's parameters (computed under torch.no_grad() or torch.inference_mode(), "
                               ".detach()ed, or through numpy): no layer has a gradient; compute it with autograd on")
        same = torch.isclose(loss.detach(), again.detach(), rtol=1e-5, atol=1e-7, equal_nan=True) | (
            loss.detach() == again.detach())  # (== for infinities; a NaN loss is named later, with its pairs)
        if not bool(same.all()):
            raise InvalidInput(self._random_message())
        self._loss_checked = True

    def _random_message(self) -> str:
        return (f"{type(self.policy).__name__}.per_sample_loss draws random numbers, so its scores would change "
                "from run to run and between a pair alone and in a batch: draw the noise (and flow/diffusion "
                "times) once, e.g. in __init__ as buffers, as the built-in flow policy does "
                "(register_buffer('draw_noise', torch.randn(n, A, generator=g)))")

    def _policy_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        with _policy_errors(self.policy):
            return self.policy.per_sample_loss(obs, action)

    def _sampler_ok(self, obs: torch.Tensor, action: torch.Tensor) -> bool:
        """Whether the grad-sampler applies; on first use, check it against vmap on up to four distinct pairs."""
        if self._sampler is None:
            return False
        if not self._sampler_checked:
            # identical rows cannot show rows mixed or mis-split (a robot idle at the start of its demo
            # repeats a pair): vmap until a batch holds two distinct pairs
            flat = torch.cat([obs.reshape(len(obs), -1), action.reshape(len(action), -1)], 1).float().cpu().numpy()
            rows = np.sort(np.unique(flat, axis=0, return_index=True)[1])[:4] if len(flat) else flat[:0, 0]
            if len(rows) < 2:
                return False
            pick = torch.as_tensor(rows, device=obs.device)
            o, a = obs[pick], action[pick]
            try:
                ref = self._vmap_or_loop(o, a)
                # (a pair whose gradient is not finite compares with nothing: NaN != NaN turned the fast path
                # off for good, at twice the time; the check waits for a batch of two finite ones)
                ok = torch.stack([torch.isfinite(g.reshape(len(g), -1)).all(1) for g in ref.values()]).all(0)
                if int(ok.sum()) < 2:
                    return False
                self._sampler_checked = True
                err = _rel_err({k: g[ok] for k, g in self._sampler(o, a).items()}, {k: g[ok] for k, g in ref.items()})
                why = ("disagree with vmap (the loss mixes batch rows, a layer's input is not batch-first, or a "
                       "parameter is shared between layers: tied weights?)")
            except InvalidInput:  # the policy's own fault (e.g. random draws in its loss): no path can help
                raise
            except Exception as e:  # noqa: BLE001 -- e.g. a selected layer applied to a batch-independent input
                self._sampler_checked = True
                err, why = float("inf"), f"failed ({type(e).__name__}: {e})"
            if not err < 1e-3:
                log.warning("per-pair gradients from one batched backward %s; using vmap (or, where vmap "
                            "fails, a per-pair loop)", why)
                self._sampler = None
        return self._sampler is not None

    def _vmap_or_loop(self, obs: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        if self._use_vmap:
            try:
                return self._vmapped(self._selected, obs, action)
            except Exception as e:  # vmap cannot trace some modules (data-dependent control flow, ...)
                if "randomness" in str(e):  # torch.func: a random call inside the loss (seeded or not)
                    raise InvalidInput(self._random_message()) from None
                grads = self._loop(obs, action)  # (a pair the policy's own code fails on fails here too: not vmap's fault)
                log.warning("vmap of the per-sample gradient failed (%s: %s); falling back to a per-pair loop",
                            type(e).__name__, e)
                self._use_vmap = False
                return grads
        return self._loop(obs, action)

    def _loop(self, obs: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
        with _policy_errors(self.policy):
            return loop_gradients(self.policy, self.param_names, obs, action)

    def _vectors(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit vectors and the norms of the (projected) raw gradients they are the direction of."""
        with _policy_errors(self.policy):  # (e.g. the one-backward path on a pair the policy cannot take)
            return self._vectors_of(obs, action)

    def losses(self, obs_windows: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``per_sample_loss`` of each pair, float64 (to tell a NaN loss from values too large)."""
        out = []
        with torch.enable_grad():  # (as in _check_loss: a loss may take gradients of its inputs)
            for lo, hi in _batches(len(obs_windows), self.batch_size, False, ""):
                o = torch.as_tensor(np.asarray(obs_windows[lo:hi], np.float32)).to(self.device, self.dtype)
                a = torch.as_tensor(np.asarray(actions[lo:hi], np.float32)).to(self.device, self.dtype)
                out.append(self._policy_loss(o, a).detach().double().cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0)

    def _vectors_of(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._check_loss(obs, action)
        if self.projector is not None and self._sampler_ok(obs, action):
            try:
                return _unit_norm(self._sampler.project(obs, action, self.projector))  # fused: stays in cache
            except InputModified as e:
                self._sampler_off(e)
        grads = self.raw_gradients(obs, action)
        flat = {n: g.reshape(g.shape[0], -1) for n, g in grads.items()}
        if self.projector is None:
            z = torch.cat([flat[n] for n in self.param_names], dim=1)
        else:
            z = self.projector.project(flat)
        # g / |g| then P, then / |P(g/|g|)|: OPORP is linear, so normalising the sketch alone is the same.
        # _unit_norm scales by the largest entry first: |g|^2 of a large gradient (1e20) overflows float32.
        return _unit_norm(z)

    def featurize(self, obs_windows: np.ndarray, actions: np.ndarray, progress: bool = False, desc: str = "featurize") -> np.ndarray:
        """``obs_windows[N, H, D]``, ``actions[N, A]`` -> float32 ``[N, dim]`` unit vectors."""
        return self.featurize_with_norms(obs_windows, actions, progress, desc)[0]

    def featurize_with_norms(self, obs_windows: np.ndarray, actions: np.ndarray, progress: bool = False,
                             desc: str = "featurize", on_batch: Callable[[int], object] | None = None,
                             ) -> tuple[np.ndarray, np.ndarray]:
        """The unit vectors of :meth:`featurize` and float64 ``[N]`` norms of the (projected) raw
        gradients, ``|P(grad)|``: ``norm * vector`` is the projected raw gradient, which the averaged
        influence (the paper's eq. 4) sums over the validation pairs. ``on_batch(n)`` is called after
        each batch of ``n`` pairs (a caller's progress bar)."""
        obs_windows = np.asarray(obs_windows, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        if obs_windows.ndim != 3 or obs_windows.shape[1] != self.history:
            raise InvalidInput(f"observation windows must be [N, {self.history}, D], got {obs_windows.shape}")
        n = obs_windows.shape[0]
        out = np.empty((n, self.dim), dtype=np.float32)
        norms = np.empty(n, dtype=np.float64)
        for lo, hi in _batches(n, self.batch_size, progress, desc):  # (in the policy's dtype: float64 crashed)
            o = torch.from_numpy(obs_windows[lo:hi]).to(self.device, self.dtype)
            a = torch.from_numpy(actions[lo:hi]).to(self.device, self.dtype)
            v, nrm = self._vectors(o, a)
            out[lo:hi], norms[lo:hi] = v.float().cpu().numpy(), nrm.double().cpu().numpy()  # (bf16: no numpy dtype)
            if on_batch is not None:
                on_batch(hi - lo)
        return out, norms


def _unit_norm(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows scaled to unit norm (by their largest entry first, so tiny gradients do not underflow and
    large ones do not overflow), and the rows' norms in float64 (exactly 0 for a zero row)."""
    raw_peak = z.abs().amax(dim=1, keepdim=True)
    peak = raw_peak.clamp_min(1e-38)
    z = z / peak
    n = z.norm(dim=1, keepdim=True).clamp_min(1e-30)
    return z / n, torch.where(raw_peak > 0, peak.double() * n.double(), 0.0).reshape(-1)


def _rel_err(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """Worst pair's ||a - b|| / ||b|| over all parameters (float32 round-off of two summation
    orders is ~1e-6; a loss that mixes batch rows gives O(1))."""
    diff = sum(((a[n] - b[n]).double().reshape(b[n].shape[0], -1) ** 2).sum(1) for n in b)
    ref = sum((b[n].double().reshape(b[n].shape[0], -1) ** 2).sum(1) for n in b)
    return float((diff.sqrt() / ref.sqrt().clamp_min(1e-30)).max())


class _LossModule(nn.Module):
    """Exposes ``policy.per_sample_loss`` as ``forward`` so ``functional_call`` can swap parameters."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.policy.per_sample_loss(obs, action)


def loop_gradients(policy: nn.Module, names: Sequence[str], obs: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
    """The obvious reference: one ``autograd.grad`` per pair. Also the fallback path."""
    params = dict(policy.named_parameters())
    sel = [params[n] for n in names]
    rows = []
    with grads_on(sel):  # (and autograd on: a factory that turned it off globally, as inference code does)
        for i in range(obs.shape[0]):
            loss = policy.per_sample_loss(obs[i : i + 1], action[i : i + 1])[0]
            g = torch.autograd.grad(loss, sel, allow_unused=True)  # (a selected layer the loss does not use)
            rows.append([torch.zeros_like(p) if gi is None else gi for p, gi in zip(sel, g)])
    return {n: torch.stack([r[j] for r in rows]) for j, n in enumerate(names)}


_OURS = str(Path(__file__).resolve().parent)  # indexer/: an error raised in QoQ's own code is QoQ's


@contextlib.contextmanager
def _policy_errors(policy: nn.Module) -> Iterator[None]:
    """Errors raised while the policy's loss or its gradient runs: as :func:`_blame` decides."""
    try:
        yield
    except InvalidInput:
        raise
    except Exception as e:  # noqa: BLE001 -- the policy's own code: named, not a traceback
        err = _blame(policy, e)
        if err is e:
            raise
        raise err from e


def _blame(policy: nn.Module, e: Exception) -> Exception:
    """What to raise for ``e``, raised while the policy's loss or its gradient ran: :func:`policy_failed`
    when the innermost frame outside torch and numpy is not QoQ's own (the policy's code, or torch on data it
    cannot take); ``e`` itself for running out of memory or a fault in QoQ's code (its traceback kept)."""
    if isinstance(e, (MemoryError, torch.OutOfMemoryError)) or any(
            m in str(e) for m in ("out of memory", "can't allocate memory")):
        return e
    frames = [f.filename for f in traceback.extract_tb(e.__traceback__)]
    lib = (str(Path(torch.__file__).parent), str(Path(np.__file__).parent))
    own = [f for f in frames if not f.startswith(lib)]
    if own and os.path.realpath(own[-1]).startswith(_OURS):
        return e
    return policy_failed(policy, e)


def policy_failed(policy: nn.Module, e: Exception) -> InvalidInput:
    """The policy's own ``per_sample_loss`` (or its gradient) raised: one line naming it (a traceback)."""
    return InvalidInput(f"{type(policy).__name__}.per_sample_loss failed ({type(e).__name__}: {str(e)[:300]}); "
                        "the policy's code, or data it cannot take (e.g. an index out of an embedding's range)")


def _batches(n: int, size: int, progress: bool, desc: str) -> Iterator[tuple[int, int]]:
    starts = range(0, n, size)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=desc, unit="batch", total=-(-n // size), leave=False)
    for lo in starts:
        yield lo, min(n, lo + size)
