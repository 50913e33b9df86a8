"""Users' own policies at the edges the fast paths do not cover (found by a review of the bring-your-own-
policy path): random draws vmap cannot see, the per-pair loop's own failures, float64 weights, and a
loss that raises or returns NaN. Every score is checked against the slow reference (loop_gradients)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from qoq.indexer.config import ProjectorConfig
from qoq.indexer.errors import InvalidInput
from qoq.indexer.featurize import Featurizer, loop_gradients
from server_fixtures import artefacts  # noqa: F401


class _Policy(nn.Module):
    history = 1

    def __init__(self, kind: str = "ok"):
        super().__init__()
        self.kind = kind
        self.net = nn.Linear(3, 2)
        self.spare = nn.Linear(3, 2)  # in the default layers, used by no loss but "uses_spare"
        self.table = nn.Embedding(4, 2)

    def default_layers(self):
        return ["net.*", "spare.*"]

    def per_sample_loss(self, obs, action):
        x = obs[:, -1]
        out = self.net(x)
        if self.kind in ("branchy", "branchy_random") and float(out.detach().sum()) > 0:  # (vmap cannot trace it)
            out = out * 2
        if self.kind == "branchy_random":  # (torch draws on the loop's path: vmap never saw them)
            out = out + torch.randn_like(out)
        if self.kind == "np_random":
            out = out + torch.as_tensor(np.random.normal(size=out.shape), dtype=out.dtype)
        if self.kind == "lookup":  # an index out of the embedding's range on some pairs
            out = out + self.table(x[:, 0].long())
        if self.kind == "nan":
            out = out * torch.sqrt(x[:, :1] - 10.0)  # NaN for ordinary values
        return ((out - action) ** 2).sum(-1)


def _data(n=6, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 1, 3)).astype(np.float32), rng.normal(size=(n, 2)).astype(np.float32)


def _reference(policy: nn.Module, names, obs, act) -> np.ndarray:
    g = loop_gradients(policy, names, torch.as_tensor(obs, dtype=policy.net.weight.dtype),
                       torch.as_tensor(act, dtype=policy.net.weight.dtype))
    z = torch.cat([g[n].reshape(len(obs), -1) for n in names], 1).double()
    return (z / z.norm(dim=1, keepdim=True)).numpy()


@pytest.mark.parametrize("kind", ["np_random", "branchy_random"])
def test_random_draws_vmap_cannot_see_are_refused(kind):
    """numpy draws, and torch draws behind data-dependent control flow (scored by the per-pair loop, where
    vmap's randomness check never runs), changed the scores and the kept set from run to run."""
    torch.manual_seed(0)
    f = Featurizer(_Policy(kind), projector=ProjectorConfig(None))
    with pytest.raises(InvalidInput, match="draws random numbers"):
        f.featurize(*_data())


def test_the_per_pair_loop_takes_unused_layers_and_a_factory_that_turned_grad_off():
    """A selected layer the loss does not use failed autograd.grad ('appears to not have been used'), and
    torch.set_grad_enabled(False) in a factory ('does not require grad'); both are zeros / fine now."""
    torch.manual_seed(1)
    m = _Policy("branchy")
    f = Featurizer(m, projector=ProjectorConfig(None))
    obs, act = _data()
    prev = torch.is_grad_enabled()
    torch.set_grad_enabled(False)  # (what the factory did)
    try:
        got = f.featurize(obs, act)
    finally:
        torch.set_grad_enabled(prev)
    assert not f._use_vmap  # (the loop's path)
    want = _reference(m, f.param_names, obs, act)
    np.testing.assert_allclose(got, want, atol=2e-6)
    spare = [i for i, n in enumerate(f.param_names) if n.startswith("spare.")]
    assert spare and not got[:, 8:].any()  # spare.weight / bias (after net's 6 + 2): exactly zero


def test_a_float64_policy_is_fed_float64():
    """Inputs were always float32: 'mat1 and mat2 must have the same dtype' (a traceback)."""
    torch.manual_seed(2)
    m = _Policy("ok").double()
    f = Featurizer(m, projector=ProjectorConfig(None))
    obs, act = _data()
    got = f.featurize(obs, act)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, _reference(m, f.param_names, obs, act), atol=1e-6)


def test_a_loss_that_raises_is_named_and_does_not_turn_vmap_off_for_good():
    """An IndexError in the policy's loss on one pair was a traceback, and the server's featurizer took it
    for a vmap limitation: every later pair went through the slow per-pair loop."""
    torch.manual_seed(3)
    f = Featurizer(_Policy("lookup"), projector=ProjectorConfig(None))
    obs, act = _data()
    obs[:, 0, 0] = np.arange(6) % 4  # (indices in range)
    f.featurize(obs, act)
    bad = obs.copy()
    bad[2, 0, 0] = 9  # out of the embedding's 4 rows
    with pytest.raises(InvalidInput, match=r"_Policy.per_sample_loss failed \((IndexError|RuntimeError)"):
        f.featurize(bad, act)
    assert f._use_vmap
    f.featurize(obs, act)  # (the next pairs are scored as before)


def test_a_nan_loss_is_blamed_on_the_loss_not_the_data(tmp_path):
    """'gradients of [...] are not finite (obs/action values too large for float32?)' for values under 5."""
    from qoq.indexer.engine import Engine
    from qoq.indexer.index import ValidationIndex
    from qoq.indexer.trajectory import Trajectory

    f = Featurizer(_Policy("nan"), projector=ProjectorConfig(None))
    eng = Engine(f, ValidationIndex(f.dim, f.config_hash, {}), "custom", "")
    obs, act = _data()
    with pytest.raises(InvalidInput, match=r"per_sample_loss is NaN/Inf on 6 pairs of \['t'\] whose obs/action "
                                           r"values are finite, at most [0-9.]+ in size: the policy's loss"):
        eng.featurize([Trajectory("t", obs[:, 0], act, True)])


CALLS: list[str] = []


def make_printing_mlp(checkpoint):
    """A user's factory that prints while it loads (as many do) and counts its calls."""
    from qoq.indexer.policies import load_checkpoint

    CALLS.append(str(checkpoint))
    print(f"loading weights from {checkpoint} ...")
    return load_checkpoint(checkpoint)


def test_a_printing_factory_runs_once_per_build_and_serve_still_prints_its_address_first(artefacts, tmp_path):
    """index build called the factory twice (the default k above the gradient size rebuilt the engine), and
    the factory's print came before 'listening on HOST:PORT', the first stdout line scripts read."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from qoq.cli.main import main

    CALLS.clear()
    spec = "test_custom_policy_edges:make_printing_mlp"
    assert main(["index", "build", "--policy", spec, "--checkpoint", str(artefacts.checkpoint), "--validation",
                 str(artefacts.archive), "--out", str(tmp_path / "ix")]) == 0
    assert len(CALLS) == 1
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent), "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "serve", "--index", str(tmp_path / "ix"), "--store",
                          str(tmp_path / "store"), "--port", "0", "--insecure", "--featurizer-process", "off"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        first = p.stdout.readline()
    finally:
        p.terminate()
        _, err = p.communicate(timeout=60)
    assert first.startswith("listening on "), (first, err[-2000:])
    assert "loading weights from" in err


def test_default_layers_leave_out_what_the_policy_froze_unless_it_froze_everything():
    """A frozen backbone (requires_grad=False, a head trained on top) was taken in full by the default."""
    m = _Policy("ok")  # (a policy's own default_layers() are its choice, frozen or not)
    m.net.weight.requires_grad_(False)
    assert Featurizer(m, projector=ProjectorConfig(None)).param_names[0] == "net.weight"
    plain = nn.Sequential(nn.Linear(3, 4), nn.Linear(4, 2))
    plain[0].weight.requires_grad_(False)
    assert Featurizer(plain, projector=ProjectorConfig(None)).param_names == ["0.bias", "1.weight", "1.bias"]
    for p in plain.parameters():  # (an inference-style load freezes everything: all are taken, as before)
        p.requires_grad_(False)
    assert Featurizer(plain, projector=ProjectorConfig(None)).param_names == ["0.weight", "0.bias", "1.weight", "1.bias"]


def test_a_module_name_as_a_layer_pattern_and_a_factory_off_the_path_say_what_to_pass():
    from qoq.indexer.featurize import select_parameters
    from qoq.indexer.policies import load_policy

    m = nn.Sequential()
    m.add_module("trunk", nn.Linear(2, 2))
    m.add_module("head", nn.Linear(2, 2))
    with pytest.raises(InvalidInput, match=r"trunk is a module: pass 'trunk\.\*'"):
        select_parameters(m, ["trunk"])
    with pytest.raises(InvalidInput, match=r"trunk is a module: pass 'trunk\.\*'"):
        select_parameters(m, ["trunk", "head.*"], every=True)
    with pytest.raises(InvalidInput, match=r"No module named 'no_such_policy_mod' \(a module of your own: put its "
                                           r"folder on PYTHONPATH, e.g. PYTHONPATH=\. for \./no_such_policy_mod\.py\)"):
        load_policy("no_such_policy_mod:load", "x.pt")


class _Energy(_Policy):
    """A loss that takes a gradient of its input (an energy model), NaN on ordinary values."""

    def per_sample_loss(self, obs, action):
        x = obs[:, -1].detach().requires_grad_(True)
        e = (self.net(x) ** 2).sum()
        (gx,) = torch.autograd.grad(e, x, create_graph=True)
        return ((self.net(x) - action) ** 2).sum(-1) * torch.sqrt(gx[:, :1] * 0 - 1.0)[:, 0]


def test_whose_fault_an_error_is_decides_what_the_user_sees(monkeypatch):
    """An error in QoQ's own code (bf16 reached numpy) was named as the policy's per_sample_loss, without its
    traceback; running out of CPU memory too. Both are raised as they are now; the policy's own errors stay
    one line. The NaN diagnosis runs losses that take gradients of their inputs (it ran them without grad)."""
    import qoq.indexer.featurize as fz
    from qoq.indexer.engine import Engine
    from qoq.indexer.index import ValidationIndex
    from qoq.indexer.trajectory import Trajectory

    obs, act = _data()
    f = Featurizer(_Policy("ok"), projector=ProjectorConfig(None))

    import operator

    monkeypatch.setattr(fz, "_unit_norm", operator.itemgetter("no such key"))  # (raised from featurize.py's frame)
    with pytest.raises((TypeError, IndexError)) as e:
        f.featurize(obs, act)
    assert not isinstance(e.value, InvalidInput)
    monkeypatch.undo()

    class Hungry(_Policy):
        def per_sample_loss(self, obs, action):
            raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 80 GB")
    with pytest.raises(RuntimeError, match="can't allocate memory"):
        Featurizer(Hungry(), projector=ProjectorConfig(None)).featurize(obs, act)
    f = Featurizer(_Energy(), projector=ProjectorConfig(None))
    eng = Engine(f, ValidationIndex(f.dim, f.config_hash, {}), "custom", "")
    with pytest.raises(InvalidInput, match="_Energy.per_sample_loss is NaN/Inf on 6 pairs"):
        eng.featurize([Trajectory("t", obs[:, 0], act, True)])


def test_inputs_take_the_dtype_of_the_selected_parameters():
    """A frozen float64 parameter declared before the float32 net set the inputs' dtype (a dtype traceback)."""
    class F64First(nn.Module):
        history = 1

        def __init__(self):
            super().__init__()
            self.scale = nn.Parameter(torch.ones(3, dtype=torch.float64), requires_grad=False)
            self.net = nn.Linear(3, 2)

        def per_sample_loss(self, obs, action):
            return ((self.net(obs[:, -1] * self.scale.float()) - action) ** 2).sum(-1)

    f = Featurizer(F64First(), projector=ProjectorConfig(None))
    assert f.param_names == ["net.weight", "net.bias"] and f.dtype == torch.float32
    assert f.featurize(*_data()).shape == (6, 8)


class _InPlaceHead(nn.Module):
    """A Gaussian head that clamps its log-std in place on the selected Linear's output (and an inplace
    Hardtanh after the first layer): the one-backward path took the gradient w.r.t. the clamped values."""
    history = 1

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.a, self.act, self.out = nn.Linear(3, 8), nn.Hardtanh(-1.0, 1.0, inplace=True), nn.Linear(8, 4)
        with torch.no_grad():  # log-std -0.3 near obs 0 (no clamp), past 0 (clamped) for some large obs
            self.out.weight[2:] *= 4.0
            self.out.bias[2:] = -0.3 - self.out.weight[2:] @ self.act(self.a.bias.clone())

    def per_sample_loss(self, obs, action):
        y = self.out(self.act(self.a(obs[:, -1])))
        y[:, 2:].clamp_(-5.0, 0.0)
        return (0.5 * ((action - y[:, :2]) / y[:, 2:].exp()) ** 2 + y[:, 2:]).sum(1)


def test_outputs_changed_in_place_later_in_the_forward_get_their_true_gradients():
    """The first batch (checked against vmap) saturates nothing; the second does: it was scored with wrong
    gradients (cosine 0.64-0.88 with the reference: a review), the check long passed."""
    rng = np.random.default_rng(0)
    obs = (rng.standard_normal((8, 1, 3)) * 0.05).astype(np.float32)
    obs[4:] *= 200.0
    act = rng.standard_normal((8, 2)).astype(np.float32)
    pol = _InPlaceHead().eval()
    with torch.no_grad():
        pre = pol.out(pol.act(pol.a(torch.as_tensor(obs[:, -1]))))
    assert not (pre[:4, 2:] > 0).any() and (pre[4:, 2:] > 0).any()  # (only the second batch is clamped)
    ref = loop_gradients(pol, [n for n, _ in pol.named_parameters()], torch.as_tensor(obs), torch.as_tensor(act))
    flat = torch.cat([g.reshape(8, -1) for g in ref.values()], 1)
    want = (flat / flat.norm(dim=1, keepdim=True)).numpy()
    for k in (None, 16):
        f = Featurizer(pol, ["*"], ProjectorConfig(proj_dim=k), batch_size=4, device="cpu")
        v = f.featurize(obs, act)
        assert f._sampler is not None and f._sampler.copy_outputs  # (the fast path kept, on copies)
        if k is None:
            np.testing.assert_allclose(v, want, atol=1e-5)
        else:
            p = f.projector.project({n: g.reshape(8, -1) for n, g in ref.items()})
            np.testing.assert_allclose(v, (p / p.norm(dim=1, keepdim=True)).numpy(), atol=1e-5)


def test_an_input_changed_in_place_after_a_selected_layer_used_it_turns_the_fast_path_off():
    from qoq.indexer.grad_sample import GradSampler, InputModified, supported_modules

    class P(nn.Module):
        history = 1

        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(3, 2)

        def per_sample_loss(self, obs, action):
            x = obs[:, -1].clone()
            y = self.fc(x)
            x.mul_(2.0)  # (the recorded input is now twice the one the weight gradient is the product with)
            return ((y - action) ** 2).sum(1) + 0 * x.sum(1)

    pol = P()
    names = [n for n, _ in pol.named_parameters()]
    s = GradSampler(pol, names, supported_modules(pol, names))
    with pytest.raises(InputModified, match="input is changed in place"):
        s(torch.randn(4, 1, 3), torch.randn(4, 2))


def test_a_qoq_checkpoint_given_to_ones_own_factory_names_the_built_in_it_is(tmp_path, monkeypatch):
    """The README's factory given `qoq train`'s checkpoint failed with three lines of torch's missing and
    unexpected keys ("format", "policy", "state_dict", ...) and no word of what the file is (an adopter's review)."""
    from qoq.indexer.policies import build, save_checkpoint
    from qoq.indexer.policies.registry import load_policy

    ck = save_checkpoint(build("mlp", obs_dim=5, action_dim=2, hidden=8), tmp_path / "p.pt")
    (tmp_path / "mine.py").write_text(
        "import torch\nfrom torch import nn\n"
        "def load(path):\n    m = nn.Linear(5, 2)\n    m.load_state_dict(torch.load(path, weights_only=True))\n    return m\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(InvalidInput, match=r"is a checkpoint qoq train wrote, of a 'mlp' policy: --policy mlp"):
        load_policy("mine:load", ck)
