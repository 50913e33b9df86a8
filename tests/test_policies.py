"""Built-in policies: a seeded build gives the same initial weights whatever ran before it."""
from __future__ import annotations

import pytest
import torch

from qoq.indexer.policies import build

KW = {"transformer": {"d_model": 32, "ff": 64}, "mlp": {}, "flow": {}}


@pytest.mark.parametrize("name", sorted(KW))
def test_a_seeded_build_depends_on_the_seed_alone(name):
    def weights(seed):
        torch.rand(int(torch.randint(1, 50, ()).item()))  # consume the global generator by some amount
        p = build(name, seed=seed, obs_dim=5, action_dim=2, **KW[name])
        return torch.cat([v.flatten() for v in p.state_dict().values()])

    a, b, c = weights(0), weights(0), weights(1)
    assert torch.equal(a, b) and not torch.equal(a, c)
    state = torch.random.get_rng_state()
    build(name, seed=3, obs_dim=5, action_dim=2, **KW[name])
    assert torch.equal(torch.random.get_rng_state(), state)  # the caller's generator is left as it was


@pytest.mark.parametrize("name", sorted(KW))
def test_training_on_a_single_pair_gives_a_finite_policy(name):
    """One pair's unbiased std is NaN: the normaliser must not carry it into every later loss."""
    import numpy as np

    from qoq.indexer.train import TrainConfig, train_policy
    from qoq.indexer.trajectory import Trajectory

    rng = np.random.default_rng(0)
    t = Trajectory("one_step", rng.normal(size=(1, 5)), rng.normal(size=(1, 2)))
    p = build(name, seed=0, obs_dim=5, action_dim=2, **KW[name])
    r = train_policy(p, [t], TrainConfig(steps=3, batch_size=4), progress=False)
    assert np.isfinite(r.losses).all()
    assert all(torch.isfinite(v).all() for v in p.state_dict().values())


def test_transformer_feed_forward_follows_its_width():
    """ff was 1024 whatever d_model: `qoq train --width 128` and `qoq eval paper --width 128` built different
    transformers (ff 1024 vs 512), and the demo's width-64 policy had 16x-wide feed-forward layers."""
    from qoq.indexer.policies import build

    assert build("transformer", obs_dim=3, action_dim=2, d_model=32).ff == 128
    assert build("transformer", obs_dim=3, action_dim=2, d_model=32, ff=48).ff == 48
    assert build("transformer", obs_dim=3, action_dim=2).ff == 1024  # the default width, as before
