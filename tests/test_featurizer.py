import contextlib

import numpy as np
import pytest
import torch
from torch import nn

from qoq.indexer.config import ProjectorConfig
from qoq.indexer.errors import InvalidInput
from qoq.indexer.featurize import Featurizer, loop_gradients, select_parameters
from qoq.indexer.policies import build

# vmap and the per-pair loop run the same float32 kernels in different batch shapes;
# they agree to float32 round-off. Relative tolerance stated here:
RTOL = 1e-4


def _inputs(policy, n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, policy.history, policy.obs_dim, generator=g), torch.randn(n, policy.action_dim, generator=g)


@pytest.mark.parametrize("path", ["grad_sampler", "vmap"])
@pytest.mark.parametrize("name,kw,layers", [
    ("mlp", {}, ["*"]),
    ("transformer", {"d_model": 32, "ff": 64, "history": 4}, ["*"]),  # pos embedding: vmap path
    ("transformer", {"d_model": 32, "ff": 64, "history": 4}, None),  # default layers: grad-sampler path
    ("flow", {}, ["*"]),
])
def test_fast_gradients_match_per_pair_backward(name, kw, layers, path):
    torch.manual_seed(0)
    policy = build(name, obs_dim=5, action_dim=3, **kw)
    f = Featurizer(policy, layers=layers, projector=ProjectorConfig(None))
    if path == "vmap":
        f._sampler = None
    elif f._sampler is None:
        pytest.skip("parameters outside Linear/LayerNorm: no grad-sampler path")
    obs, act = _inputs(policy)
    fast = f.raw_gradients(obs, act)
    if path == "grad_sampler":  # a sampler that disagrees with vmap is dropped for vmap: that must not hide here
        assert f._sampler is not None, "the grad-sampler disagreed with vmap on its first batch"
    # the obviously-correct reference: loss.backward() per pair
    for i in range(obs.shape[0]):
        policy.zero_grad()
        for p in policy.parameters():
            p.requires_grad_(True)
        policy.per_sample_loss(obs[i : i + 1], act[i : i + 1])[0].backward()
        for n, p in policy.named_parameters():
            if n not in fast:
                continue
            ref = p.grad
            scale = ref.abs().max().clamp_min(1e-8)
            assert torch.allclose(fast[n][i], ref, atol=RTOL * scale, rtol=RTOL), (name, n, i)


def test_exact_features_are_normalised_concatenated_gradients():
    torch.manual_seed(1)
    policy = build("mlp", obs_dim=4, action_dim=2, hidden=16)
    f = Featurizer(policy, layers=["trunk.*", "head.*"], projector=ProjectorConfig(None))
    obs, act = _inputs(policy, 5)
    v = f.featurize(obs.numpy(), act.numpy())
    ref = loop_gradients(policy, f.param_names, obs, act)
    flat = torch.cat([ref[n].reshape(5, -1) for n in f.param_names], 1)
    flat = flat / flat.norm(dim=1, keepdim=True)
    np.testing.assert_allclose(v, flat.numpy(), atol=1e-5)
    assert v.shape == (5, f.n_params)


@pytest.mark.parametrize("name,kw", [("mlp", {"hidden": 16}), ("transformer", {"d_model": 32, "ff": 64, "history": 3}),
                                     ("flow", {"hidden": 16})])
def test_projected_features_equal_oporp_of_reference_and_are_unit(name, kw):
    """The fused path (gradients formed a few pairs at a time and projected in cache) against
    OPORP of per-pair loss.backward() gradients."""
    torch.manual_seed(2)
    policy = build(name, obs_dim=4, action_dim=2, **kw)
    f = Featurizer(policy, projector=ProjectorConfig(64, seed=3))
    assert f._sampler is not None
    obs, act = _inputs(policy, 7)
    v = f.featurize(obs.numpy(), act.numpy())
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    ref = loop_gradients(policy, f.param_names, obs, act)
    z = f.projector.project({n: ref[n].reshape(7, -1) for n in f.param_names})
    z = z / z.norm(dim=1, keepdim=True)
    np.testing.assert_allclose(v, z.numpy(), atol=1e-5)


class Branchy(nn.Module):
    """A policy vmap cannot trace: data-dependent Python control flow."""

    history = 1

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 2)

    def per_sample_loss(self, obs, action):
        out = self.lin(obs[:, 0])
        if float(out.sum()) > 0:  # .item()-style control flow breaks vmap
            out = out * 2
        return ((out - action) ** 2).sum(-1)


def test_fallback_for_modules_vmap_cannot_handle(caplog):
    torch.manual_seed(3)
    m = Branchy()
    f = Featurizer(m, layers=["*"], projector=ProjectorConfig(None))
    obs, act = torch.randn(4, 1, 3), torch.randn(4, 2)
    with caplog.at_level("WARNING"):
        g = f.raw_gradients(obs, act)
    assert not f._use_vmap and "falling back" in caplog.text
    ref = loop_gradients(m, ["lin.weight", "lin.bias"], obs, act)
    for n in ref:
        torch.testing.assert_close(g[n], ref[n])


def test_deterministic_per_seed_and_batch_independent():
    torch.manual_seed(4)
    policy = build("transformer", obs_dim=5, action_dim=3, d_model=32, ff=64, history=3)
    obs, act = _inputs(policy, 9)
    a = Featurizer(policy, projector=ProjectorConfig(128, seed=7), batch_size=4).featurize(obs.numpy(), act.numpy())
    b = Featurizer(policy, projector=ProjectorConfig(128, seed=7), batch_size=4).featurize(obs.numpy(), act.numpy())
    c = Featurizer(policy, projector=ProjectorConfig(128, seed=8), batch_size=4).featurize(obs.numpy(), act.numpy())
    d = Featurizer(policy, projector=ProjectorConfig(128, seed=7), batch_size=9).featurize(obs.numpy(), act.numpy())
    assert np.array_equal(a, b)  # bit-identical
    assert not np.allclose(a, c)
    np.testing.assert_allclose(a, d, atol=1e-5)


def test_layer_globs_and_config_hash():
    policy = build("transformer", obs_dim=5, action_dim=3, d_model=32, ff=64, history=2)
    assert all(n.startswith("blocks.0.") for n in select_parameters(policy, ["blocks.0.*"]))
    assert "encoder.weight" not in Featurizer(policy).param_names  # default excludes the input encoder
    assert len(select_parameters(policy, ["*"])) == len(list(policy.parameters()))
    with pytest.raises(InvalidInput, match="match no parameter"):
        select_parameters(policy, ["nonexistent.*"])
    with pytest.raises(InvalidInput, match=r"pattern \['trnk\.\*'\] matches no parameter \(the others match"):
        select_parameters(policy, ["head.*", "trnk.*"], every=True)  # (a typo beside a match was dropped)
    assert select_parameters(policy, ["head.*", "trnk.*"]) == select_parameters(policy, ["head.*"])  # (a recorded
    # index's patterns, a policy's default_layers() naming optional parts: as before)
    base = Featurizer(policy, checkpoint_digest="abc").config_hash
    assert base == Featurizer(policy, checkpoint_digest="abc").config_hash
    assert base != Featurizer(policy, checkpoint_digest="abd").config_hash
    assert base != Featurizer(policy, layers=["head.*"], checkpoint_digest="abc").config_hash
    assert base != Featurizer(policy, projector=ProjectorConfig(4096), checkpoint_digest="abc").config_hash
    assert base != Featurizer(policy, projector=ProjectorConfig(8192, seed=1), checkpoint_digest="abc").config_hash
    assert base != Featurizer(policy, checkpoint_digest="abc", policy_name="pkg.mod:other").config_hash
    other = build("transformer", obs_dim=5, action_dim=3, d_model=32, ff=64, history=3)  # same patterns, other history
    assert base != Featurizer(other, checkpoint_digest="abc").config_hash


def test_wrong_window_shape_is_a_clear_error():
    policy = build("transformer", obs_dim=5, action_dim=3, d_model=32, ff=64, history=4)
    with pytest.raises(InvalidInput, match=r"\[N, 4, D\]"):
        Featurizer(policy).featurize(np.zeros((3, 2, 5)), np.zeros((3, 3)))


class BatchMixer(nn.Module):
    """Breaks the per-row assumption: each pair's loss sees the batch mean."""

    history = 1

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 2)

    def per_sample_loss(self, obs, action):
        x = obs[:, 0]
        return ((self.lin(x - x.mean(0)) - action) ** 2).sum(-1)


def test_grad_sampler_falls_back_when_the_loss_mixes_batch_rows(caplog):
    torch.manual_seed(5)
    m = BatchMixer()
    f = Featurizer(m, layers=["*"], projector=ProjectorConfig(None))
    obs, act = torch.randn(4, 1, 3), torch.randn(4, 2)
    with caplog.at_level("WARNING"):
        g = f.raw_gradients(obs, act)
    assert f._sampler is None and "using vmap" in caplog.text
    ref = f._vmap_or_loop(obs, act)
    for n in ref:
        torch.testing.assert_close(g[n], ref[n])


@pytest.mark.parametrize("first", [2, 5])
def test_grad_sampler_check_is_not_fooled_by_repeated_pairs(first, caplog):
    """A demo that starts idle repeats its first pair: the check compared rows 0 and 1 only, so
    identical rows passed a loss that mixes the batch, and its wrong gradients were used for good.
    Repeated rows are skipped (a batch of repeats alone waits for the next batch). Against vmap."""
    torch.manual_seed(5)
    m = BatchMixer()
    f = Featurizer(m, layers=["*"], projector=ProjectorConfig(None))
    obs, act = torch.randn(6, 1, 3), torch.randn(6, 2)
    obs[1:first], act[1:first] = obs[0], act[0]
    with caplog.at_level("WARNING"):
        head = f.raw_gradients(obs[:first], act[:first])  # only repeats: no verdict yet, vmap answers
        assert f._sampler is not None and not f._sampler_checked
        g = f.raw_gradients(obs, act)
    assert f._sampler is None and "using vmap" in caplog.text
    for n, r in f._vmap_or_loop(obs, act).items():
        torch.testing.assert_close(g[n], r)
        torch.testing.assert_close(head[n], f._vmap_or_loop(obs[:first], act[:first])[n])


def test_grad_sampler_check_waits_for_finite_gradients(caplog):
    """A pair whose gradient overflows in the first batch of distinct pairs compared NaN with NaN: the
    batched backward was dropped for good (about twice the time) with a warning that the loss mixes batch
    rows (found by a review). Rows with a non-finite gradient are left out of the check; with fewer than two
    finite ones it waits for the next batch."""
    torch.manual_seed(0)
    f = Featurizer(build("mlp", obs_dim=3, action_dim=2, hidden=16), projector=ProjectorConfig(None))
    obs, act = torch.randn(6, 1, 3), torch.randn(6, 2)
    bad = obs.clone()
    bad[0] = 3e38  # finite input, inf/NaN gradient
    with caplog.at_level("WARNING"):
        f.raw_gradients(bad[:2], act[:2])  # one finite row: no verdict yet
        assert f._sampler is not None and not f._sampler_checked
        g = f.raw_gradients(bad, act)
    assert f._sampler is not None and f._sampler_checked and "using vmap" not in caplog.text
    for n, r in f._vmap_or_loop(bad[1:], act[1:]).items():
        torch.testing.assert_close(g[n][1:], r)


@pytest.mark.parametrize("layers", [None, ["*.weight"], ["blocks.0.ln1.bias", "blocks.1.ff1.*", "head.out.weight"]])
@pytest.mark.parametrize("cache_bytes", [4 << 20, 1])
def test_fused_projection_per_module_equals_oporp_of_per_pair_backward(layers, cache_bytes):
    """The grad-sampler projects a module's weight and bias as one block (a Linear's bias as an extra
    input column, a LayerNorm's two vectors side by side); a module with only one of them selected is
    a block of its own. Against OPORP of per-pair loss.backward() gradients, before any
    normalisation, with blocks formed all pairs at once and one pair at a time (``cache_bytes=1``)."""
    torch.manual_seed(4)
    policy = build("transformer", obs_dim=5, action_dim=3, d_model=16, ff=32, history=3)
    f = Featurizer(policy, layers=layers, projector=ProjectorConfig(96, seed=5))
    assert f._sampler is not None
    groups = {id(m): names for m, names in f._sampler.groups()}
    assert max(len(n) for n in groups.values()) == (1 if layers and layers[0] == "*.weight" else 2)
    obs, act = _inputs(policy, 5)
    z = f._sampler.project(obs, act, f.projector, cache_bytes=cache_bytes)
    ref = loop_gradients(policy, f.param_names, obs, act)
    z_ref = f.projector.project({n: ref[n].reshape(5, -1) for n in f.param_names})
    scale = z_ref.abs().max()
    torch.testing.assert_close(z, z_ref, atol=1e-5 * scale, rtol=1e-4)


def test_sketches_of_tiny_gradients_normalise_without_underflow():
    """The fused path normalises the sketch alone (OPORP is linear, so no gradient norm is needed);
    a sketch of ~1e-30 entries, whose squared norm underflows float32, must still become a unit vector."""
    from qoq.indexer.featurize import _unit_norm

    z = torch.tensor([[3e-30, -4e-30, 0.0], [3.0, 0.0, 4.0], [0.0, 0.0, 0.0], [3e38, 3e38, 0.0]])
    assert float(z[:1].norm()) == 0.0  # the naive z / |z| would fail here
    unit, norm = _unit_norm(z)
    torch.testing.assert_close(unit, torch.tensor([[0.6, -0.8, 0.0], [0.6, 0.0, 0.8], [0.0, 0.0, 0.0],
                                                   [0.5 ** 0.5, 0.5 ** 0.5, 0.0]]))
    # the raw norms (averaged influence weighs by them) neither underflow nor overflow: float64
    assert norm.dtype == torch.float64
    np.testing.assert_allclose(norm[[0, 1, 3]].numpy(), [5e-30, 5.0, 3e38 * 2 ** 0.5], rtol=1e-6)
    assert float(norm[2]) < 1e-60


class SeqFirst(nn.Module):
    """Row-independent, but its layers see ``[H, B, D]`` (sequence first, as nn.MultiheadAttention's
    default): the grad-sampler's batch-first split is wrong for it."""

    history = 2

    def __init__(self):
        super().__init__()
        self.enc, self.out = nn.Linear(3, 8), nn.Linear(8, 2)

    def per_sample_loss(self, obs, action):
        h = torch.tanh(self.enc(obs.transpose(0, 1)))
        return ((self.out(h.mean(0)) - action) ** 2).sum(-1)


class QueryToken(nn.Module):
    """A selected Linear applied to a batch-independent input (a learned query token)."""

    history = 1

    def __init__(self):
        super().__init__()
        self.register_buffer("token", torch.ones(1, 8))
        self.query, self.enc, self.out = nn.Linear(8, 8), nn.Linear(3, 8), nn.Linear(8, 2)

    def per_sample_loss(self, obs, action):
        h = torch.tanh(self.enc(obs[:, -1]) + self.query(self.token))
        return ((self.out(h) - action) ** 2).sum(-1)


def _unit_reference(policy, obs, act):
    names = [n for n, _ in policy.named_parameters()]
    g = loop_gradients(policy, names, torch.from_numpy(obs), torch.from_numpy(act))
    z = torch.cat([g[n].reshape(len(obs), -1) for n in names], 1).double()
    return (z / z.norm(dim=1, keepdim=True)).numpy()


@pytest.mark.parametrize("cls, first", [(SeqFirst, 1), (SeqFirst, 6), (QueryToken, 4)])
def test_grad_sampler_check_needs_two_rows_and_survives_policies_it_cannot_split(cls, first, caplog):
    """The check against vmap waits for a batch of two or more (one row cannot show a wrong split;
    it used to pass vacuously and the sampler was trusted for good), and a sampler that raises falls
    back to vmap instead of failing the call. Against the per-pair autograd loop."""
    torch.manual_seed(0)
    m = cls()
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(6, m.history, 3)).astype(np.float32)
    act = rng.normal(size=(6, 2)).astype(np.float32)
    f = Featurizer(m, layers=["*"], projector=ProjectorConfig(None))
    with caplog.at_level("WARNING"):
        head = f.featurize(obs[:first], act[:first])
        v = f.featurize(obs, act)
    assert f._sampler is None and "using vmap" in caplog.text
    np.testing.assert_allclose(v, _unit_reference(m, obs, act), atol=1e-5)
    np.testing.assert_allclose(head, v[:first], atol=1e-5)


@pytest.mark.parametrize("k", [None, 64])
@pytest.mark.parametrize("sampler", [True, False])
def test_large_gradients_stay_unit_vectors(k, sampler):
    """Finite observations of 1e12 give gradients whose squared norm overflows float32: the
    exact and vmap paths returned zero vectors (score 0, accepted into a validation set)."""
    torch.manual_seed(0)
    m = build("mlp", obs_dim=3, action_dim=2, hidden=16)
    f = Featurizer(m, layers=["*"], projector=ProjectorConfig(k))
    if not sampler:
        f._sampler = None
    rng = np.random.default_rng(0)
    obs = (rng.normal(size=(4, 1, 3)) * 1e12).astype(np.float32)
    act = rng.normal(size=(4, 2)).astype(np.float32)
    v = f.featurize(obs, act)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=1e-5)
    if k is None:
        np.testing.assert_allclose(v, _unit_reference(m, obs, act), atol=1e-5)


def test_indexes_written_before_balanced_bins_keep_their_binning_and_hash():
    """A config without ``binning`` (written before it existed) reads as the old fixed-length bins
    and hashes as it did; the balanced default hashes differently, so the two never mix."""
    import hashlib
    import json

    from qoq.indexer.config import FeaturizerConfig

    new = FeaturizerConfig("mlp", "abc", ("*",), ProjectorConfig(64))
    old = new.to_dict()
    assert old["projector"].pop("binning") == "balanced"
    legacy = FeaturizerConfig.from_dict(old)
    assert legacy.projector.binning == "unpadded"
    blob = json.dumps(old, sort_keys=True, separators=(",", ":")).encode()
    # e512450f...: this config's hash as the code before binning existed computed it (commit 809e075)
    assert legacy.config_hash() == hashlib.sha256(blob).hexdigest()[:16] == "e512450fd3e6e31f" != new.config_hash()
    assert FeaturizerConfig.from_dict(new.to_dict()) == new
    torch.manual_seed(0)
    m = build("mlp", obs_dim=3, action_dim=2, hidden=16)
    f = Featurizer(m, projector=legacy.projector)
    assert f.projector.binning == "unpadded" and f.config.projector == legacy.projector


class _Custom(nn.Module):
    """A user's policy: no obs_dim/action_dim attributes; the loss is chosen per test."""

    history = 1

    def __init__(self, kind: str = "ok"):
        super().__init__()
        self.kind = kind
        self.net = nn.Linear(3, 2)

    def per_sample_loss(self, obs, action):
        err = (self.net(obs[:, -1]) - action) ** 2
        if self.kind == "mean":
            return err.sum(-1).mean()
        if self.kind == "per_dim":
            return err
        if self.kind == "random":  # a flow-matching-style loss with fresh draws
            return ((self.net(obs[:, -1] + torch.randn_like(obs[:, -1])) - action) ** 2).sum(-1)
        if self.kind == "detached":
            return err.sum(-1).detach()
        if self.kind == "no_grad":  # inference code's habit
            with torch.no_grad():
                return ((self.net(obs[:, -1]) - action) ** 2).sum(-1)
        return err.sum(-1)

    def default_layers(self):
        return "net.weight" if self.kind == "one_glob" else ["net.*"]


@pytest.mark.parametrize("kind,message", [("mean", r"one loss per pair \(Tensor\[2\] for 2 pairs\), got \(\)"),
                                          ("per_dim", r"got \(2, 2\)"), ("random", "draws random numbers"),
                                          ("detached", "no autograd graph"), ("no_grad", r"torch.no_grad\(\)")])
def test_a_custom_loss_of_the_wrong_shape_or_with_fresh_draws_is_refused(kind, message):
    """A batch-mean or per-dim loss failed deep in autograd (tracebacks); a loss with fresh draws fell
    back to a per-pair loop whose scores changed run to run (found by a custom-policy review). A loss cut
    off from the parameters was refused as zero gradients, with advice to choose other layers."""
    f = Featurizer(_Custom(kind), projector=ProjectorConfig(None))
    with pytest.raises(InvalidInput, match=message):
        f.featurize(np.zeros((4, 1, 3), np.float32) + np.arange(4)[:, None, None], np.ones((4, 2), np.float32))


def test_a_policy_holding_an_integer_parameter_is_featurized():
    """The loss check turned requires_grad on for every parameter: torch refuses it on an integer one (a step
    counter kept as a frozen parameter), a traceback where the featurizer had worked (found by a review)."""
    m = _Custom()
    m.steps = nn.Parameter(torch.zeros((), dtype=torch.long), requires_grad=False)
    f = Featurizer(m, projector=ProjectorConfig(None))
    obs, act = np.arange(12, dtype=np.float32).reshape(4, 1, 3), np.ones((4, 2), np.float32)
    got = f.featurize(obs, act)
    assert got.shape == (4, 8) and np.isfinite(got).all() and f.param_names == ["net.weight", "net.bias"]
    assert not any(p.requires_grad for p in f.policy.parameters())  # (the featurizer's copy: put back as they were)


def test_a_featurizer_leaves_the_callers_policy_as_it_was(caplog):
    """It put the caller's module in eval mode with every requires_grad off (a notebook's next training step
    failed: "element 0 of tensors does not require grad"), and a second Featurizer on it then took the frozen
    backbone too (every flag off looked like "all frozen"): a library walkthrough."""
    class NoDefault(_Custom):
        default_layers = None  # (the default: every parameter the policy did not freeze)

    m = NoDefault()
    m.net.weight.requires_grad_(False)  # (a frozen backbone: the default layers leave it out)
    m.train()
    obs, act = np.arange(12, dtype=np.float32).reshape(4, 1, 3), np.ones((4, 2), np.float32)
    first = Featurizer(m, projector=ProjectorConfig(None))
    assert m.training and [p.requires_grad for p in m.parameters()] == [False, True]
    second = Featurizer(m, projector=ProjectorConfig(None))
    assert first.param_names == second.param_names == ["net.bias"]
    np.testing.assert_array_equal(first.featurize(obs, act), second.featurize(obs, act))
    own = Featurizer(m, projector=ProjectorConfig(None), copy_policy=False)  # (an engine's own, loaded policy)
    assert own.policy is m and not m.training and Featurizer(m, projector=ProjectorConfig(None)).param_names == ["net.bias"]
    held = NoDefault()
    held.cache = held.net.weight * 2  # (a computed tensor: deepcopy refuses it, as weight_norm's)
    with caplog.at_level("WARNING", logger="qoq.indexer.featurize"):
        inplace = Featurizer(held, projector=ProjectorConfig(None))
    assert inplace.policy is held and "cannot be copied" in caplog.text and "featurizing it in place" in caplog.text
    got = inplace.featurize(obs, act)
    assert got.shape == (4, 8) and np.isfinite(got).all()  # (weight and bias: nothing frozen in this one)
    with pytest.raises(InvalidInput, match="no CUDA device") if not torch.cuda.is_available() else contextlib.nullcontext():
        Featurizer(_Custom(), projector=ProjectorConfig(None), device="cuda")


def test_default_layers_that_return_one_glob_are_that_glob_and_the_input_encoder_rule():
    """A default_layers() returning one string was split into its characters: '*' among them selected
    every parameter."""
    assert Featurizer(_Custom("one_glob"), projector=ProjectorConfig(None)).param_names == ["net.weight"]

    class Enc(nn.Module):
        history = 1

        def __init__(self):
            super().__init__()
            self.obs_encoder, self.head = nn.Linear(3, 4), nn.Linear(4, 2)

        def per_sample_loss(self, obs, action):
            return ((self.head(self.obs_encoder(obs[:, -1])) - action) ** 2).sum(-1)
    assert Featurizer(Enc(), projector=ProjectorConfig(None)).param_names == ["head.weight", "head.bias"]
