"""Simulation tests for the Can env, scripted expert, paired dataset and rollouts (robosuite)."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("robosuite")
torch = pytest.importorskip("torch")

from qoq.eval.env import ACTION_DIM, OBS_DIM, make_env  # noqa: E402
from qoq.eval.expert import record_demo  # noqa: E402
from qoq.eval.paired import grasp_and_move_only, write_paired  # noqa: E402
from qoq.eval.rollout import rollout  # noqa: E402
from qoq.indexer.storage import read_zarr  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env():
    e = make_env("can")
    yield e
    e.close()


@pytest.fixture(scope="module")
def good_demo(env):
    return record_demo(env, init_seed=0, mode="good", noise_seed=0)


class ReplayPolicy:
    """Stand-in policy: replays a fixed action sequence (then holds still with the gripper open)."""

    history = 2

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = torch.as_tensor(actions)
        self.t = 0
        self.windows: list[tuple] = []

    def act(self, obs_window: torch.Tensor) -> torch.Tensor:
        self.windows.append(obs_window.clone())
        a = self.actions[self.t] if self.t < len(self.actions) else torch.tensor([0, 0, 0, 0, 0, 0, -1.0])
        self.t += 1
        return a[None].float()


class ZeroPolicy:
    history = 1

    def act(self, obs_window: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs_window.shape[0], ACTION_DIM)


def test_reset_is_reproducible_and_obs_layout(env):
    a, b, c = env.reset(5), env.reset(5), env.reset(6)
    assert a.shape == (OBS_DIM,) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[:3], c[:3])  # another initialisation moves the can
    np.testing.assert_allclose(c[:3], env.can_pos(), atol=1e-6)
    assert np.all(np.isfinite(a))
    assert np.linalg.norm(a[7:10]) > 0.05  # relative pose is filled in at reset (robosuite leaves zeros)
    assert env.can_location() == "start_bin" and not env.is_success()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_good_expert_succeeds(env, good_demo, seed):
    traj = good_demo if seed == 0 else record_demo(env, init_seed=seed, mode="good", noise_seed=seed)
    traj.validate(OBS_DIM, ACTION_DIM)
    assert traj.success is True and traj.meta["can_location"] == "target_bin"
    assert 80 <= len(traj) <= 250
    assert traj.meta["mode"] == "good" and traj.meta["init_seed"] == seed


@pytest.mark.parametrize("mode", ["toss", "drop", "wrong_bin"])
def test_bad_modes_fail(env, mode):
    traj = record_demo(env, init_seed=3, mode=mode, noise_seed=7)
    assert traj.success is False and env.is_success() is False
    assert traj.meta["grasp_step"] is not None
    if mode == "toss":
        assert traj.meta["can_location"] == "out_of_workspace"
    if mode == "wrong_bin":
        assert traj.meta["can_location"] == "wrong_bin"


def test_noise_seed_changes_demo(env):
    a = record_demo(env, 4, "good", noise_seed=1)
    b = record_demo(env, 4, "good", noise_seed=2)
    np.testing.assert_array_equal(a.obs[0], b.obs[0])  # same initialisation
    assert len(a) != len(b) or not np.allclose(a.action, b.action)


def test_grasp_and_move_only(good_demo):
    cut = grasp_and_move_only(good_demo)
    g = good_demo.meta["grasp_step"]
    assert 0 < g and len(cut) == len(good_demo) - g
    assert cut.action[0, 6] > 0 and np.all(good_demo.action[:g, 6] < 0)
    np.testing.assert_array_equal(cut.obs, good_demo.obs[g:])
    np.testing.assert_array_equal(cut.context, good_demo.obs[:g])  # the first windows' history
    # without meta (e.g. read back from a store) it finds the closing step from the actions
    bare = type(good_demo)(good_demo.trajectory_id, good_demo.obs, good_demo.action, True)
    assert len(grasp_and_move_only(bare)) == len(cut)
    from qoq.eval.paired import with_context

    stored = type(good_demo)(cut.trajectory_id, cut.obs, cut.action, True)  # recorded before stores kept it
    np.testing.assert_array_equal(with_context([stored], [good_demo])[0].context, good_demo.obs[:g])
    assert with_context([cut], [])[0] is cut  # a context the store kept is used as it is
    with pytest.raises(ValueError, match="tail"):
        with_context([stored], [type(good_demo)(cut.trajectory_id, good_demo.obs[:-1], good_demo.action[:-1])])


def test_write_paired_store(env, tmp_path):
    stats = write_paired(tmp_path, n_pairs=2, n_validation=1, seed=0, progress=False, env=env,
                         failure_mix=(("drop", 0.5), ("wrong_bin", 0.5)))
    train = read_zarr(tmp_path / "train.zarr")
    val = read_zarr(tmp_path / "validation.zarr")
    cut = read_zarr(tmp_path / "validation_grasp_move.zarr")
    assert [t.trajectory_id for t in train] == [f"demo_{k}" for k in range(4)]
    assert [t.trajectory_id for t in val] == ["val_0"] and len(cut) == 1
    meta = json.loads((tmp_path / "stats.json").read_text())["trajectory_meta"]
    by_pair: dict[int, list] = {}
    for t in train:
        m = meta["train"][t.trajectory_id]
        assert t.success == (m["mode"] == "good")  # labels are the simulator's; good succeeded, bad failed
        by_pair.setdefault(m["pair"], []).append((t, m))
    for members in by_pair.values():
        (ta, ma), (tb, mb) = members
        assert ma["init_seed"] == mb["init_seed"] and {ma["mode"] == "good", mb["mode"] == "good"} == {True, False}
        np.testing.assert_array_equal(ta.obs[0], tb.obs[0])  # the same initial state
    assert meta["validation"]["val_0"]["init_seed"] not in {m["init_seed"] for m in meta["train"].values()}
    assert val[0].success and len(cut[0]) < len(val[0])
    np.testing.assert_array_equal(cut[0].obs, val[0].obs[len(val[0]) - len(cut[0]):])
    np.testing.assert_array_equal(cut[0].context, val[0].obs[:len(val[0]) - len(cut[0])])  # kept by the store
    assert stats["n_train"] == 4 and 0.0 <= stats["scripted_success_rate"] <= 1.0
    assert stats["bad_failure_rate"] == 1.0
    assert sorted(m["mode"] for m in meta["train"].values() if m["mode"] != "good") == ["drop", "wrong_bin"]
    assert stats["failure_mix"] == "drop=0.5,wrong_bin=0.5" and stats["n_pairs"] == 2

    # a re-recording that fails part-way leaves no stats.json vouching for stores it did not finish
    import qoq.eval.paired as paired

    def broken(*a, **kw):
        raise RuntimeError("the simulator died")

    real, paired.make_paired = paired.make_paired, broken
    try:
        with pytest.raises(RuntimeError):
            write_paired(tmp_path, n_pairs=3, n_validation=1, seed=0, progress=False, env=env)
    finally:
        paired.make_paired = real
    assert not (tmp_path / "stats.json").exists()


def test_rollout_replayed_expert_and_zero_policy(env, good_demo):
    policy = ReplayPolicy(good_demo.action)
    res = rollout(policy, env, [good_demo.meta["init_seed"]], progress=False, record=True)
    assert res.success == [True]  # the simulator is deterministic: replaying the demo succeeds
    rec = res.trajectories[0]
    w = [x.numpy() for x in policy.windows]
    assert w[0].shape == (1, 2, OBS_DIM)
    np.testing.assert_array_equal(w[0][0], rec.obs[[0, 0]])  # first observation repeated
    np.testing.assert_array_equal(w[5][0], rec.obs[[4, 5]])  # then the last H observations
    assert rec.success is True and len(rec) <= len(good_demo)
    np.testing.assert_allclose(rec.obs, good_demo.obs[: len(rec)], atol=1e-4)

    res = rollout(ZeroPolicy(), env, [0, 1, 2], progress=False, horizon=15)
    assert res.success == [False, False, False] and res.steps == [15, 15, 15]
    assert res.trajectories == [] and res.success_rate == 0.0
    own, env.horizon = env.horizon, 10  # an explicit horizon past the env's own runs to the end (was cut there)
    try:
        assert rollout(ZeroPolicy(), env, [0], progress=False, horizon=15).steps == [15]
        assert rollout(ZeroPolicy(), env, [0], progress=False).steps == [10]
    finally:
        env.horizon = own
    assert np.isnan(rollout(ZeroPolicy(), env, [], progress=False).success_rate)  # no episodes: undefined, not 0
