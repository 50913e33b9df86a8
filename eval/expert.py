"""Scripted Can expert: waypoints + a proportional controller on the eef, top-down grasp.

Every mode shares the reach-and-grasp prefix (reach above the Can, descend, close, lift) and then:

* ``good``      carry to the Can's compartment of the goal bin, lower, release, retreat;
* ``toss``      swing fast out of the workspace and release mid-motion (the can is thrown away);
* ``drop``      release part-way through the transport;
* ``wrong_bin`` place the can in one of the three other compartments.

Gaussian noise (seeded by ``noise_seed``) is added to the six arm channels of every action, and the
waypoints are jittered a little, so demos from one initialisation differ. The label is the
simulator's ``is_success()`` at the end, never the mode.
"""
from __future__ import annotations

import numpy as np

from qoq.indexer.trajectory import Trajectory

from .env import ACTION_DIM, CAN_ID, CanEnv

MODES = ("good", "toss", "drop", "wrong_bin")
NOISE_STD = 0.1  # in normalised action units (1.0 = 5 cm / 0.5 rad per step)

GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0
K_POS = 20.0  # action per metre of position error (saturates beyond 5 cm)
K_ROT = 2.0  # action per radian of orientation error (1.0 = 0.5 rad per step)
CARRY_Z = 1.05  # transport height (world z): clears the bin walls with the can hanging below
PLACE_Z = 0.95  # release height above the goal bin floor (z 0.8)
SETTLE_STEPS = 12
# The goal bin's far corner is at the edge of the Panda's reach; place the can in the near part of a
# compartment (compartments are 0.195 x 0.245 m; robosuite only checks the can centre is inside).
PLACE_OFFSET = np.array([-0.045, -0.04])


class _Episode:
    """Steps the env and records (obs before action, action) pairs; stops at the horizon."""

    def __init__(self, env: CanEnv, init_seed: int, rng: np.random.Generator, noise_std: float) -> None:
        self.env = env
        self.rng = rng
        self.noise_std = float(noise_std)
        self.obs = env.reset(init_seed)
        self.obs_log: list[np.ndarray] = []
        self.act_log: list[np.ndarray] = []
        self.done = False
        self.grasp_step: int | None = None
        self.release_step: int | None = None
        self.target_rot = _top_down(env.eef_mat())

    def act(self, arm: np.ndarray, grip: float) -> None:
        if self.done:
            return
        a = np.empty(ACTION_DIM)
        a[:6] = arm + self.rng.normal(0.0, self.noise_std, 6)
        a[6] = grip
        a = np.clip(a, -1.0, 1.0)
        if grip == GRIP_CLOSE and self.grasp_step is None:
            self.grasp_step = len(self.act_log)
        if grip == GRIP_OPEN and self.grasp_step is not None and self.release_step is None:
            self.release_step = len(self.act_log)
        self.obs_log.append(self.obs)
        self.act_log.append(a)
        self.obs, self.done = self.env.step(a)

    def arm_action(self, target: np.ndarray, k_pos: float = K_POS) -> np.ndarray:
        err = target - self.env.eef_pos()
        rot = _axis_angle(self.target_rot @ self.env.eef_mat().T)
        return np.concatenate([np.clip(k_pos * err, -1, 1), np.clip(K_ROT * rot, -1, 1)])

    def move_to(self, target: np.ndarray, grip: float, tol: float = 0.01, max_steps: int = 80) -> None:
        for _ in range(max_steps):
            if self.done or np.linalg.norm(target - self.env.eef_pos()) < tol:
                return
            self.act(self.arm_action(target), grip)

    def hold(self, target: np.ndarray, grip: float, steps: int) -> None:
        for _ in range(steps):
            self.act(self.arm_action(target), grip)


def _top_down(mat: np.ndarray) -> np.ndarray:
    """The rotation whose z axis points straight down, keeping ``mat``'s heading."""
    z = np.array([0.0, 0.0, -1.0])
    x = mat[:, 0] - mat[:, 0] @ z * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _axis_angle(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of rotation matrix ``r``."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return v / (2.0 * np.sin(angle)) * angle


def _grasp_prefix(ep: _Episode) -> None:
    """Reach above the can, descend, close the gripper and lift to carry height."""
    env, rng = ep.env, ep.rng
    can = env.can_pos()
    above = can + np.array([0.0, 0.0, 0.10]) + np.r_[rng.normal(0, 0.005, 2), rng.uniform(-0.01, 0.02)]
    ep.move_to(above, GRIP_OPEN, tol=0.015)
    can = env.can_pos()  # re-read: the can may have been nudged
    grasp = can + np.array([0.0, 0.0, 0.01])
    ep.move_to(grasp, GRIP_OPEN, tol=0.01, max_steps=30)
    ep.hold(grasp, GRIP_CLOSE, 10)
    lift = env.eef_pos().copy()
    lift[2] = CARRY_Z + rng.uniform(-0.02, 0.03)
    ep.move_to(lift, GRIP_CLOSE, tol=0.02)


def _good(ep: _Episode, bin_id: int = CAN_ID) -> None:
    env, rng = ep.env, ep.rng
    goal = env.bin_center(bin_id)
    goal[:2] += PLACE_OFFSET + rng.normal(0, 0.01, 2)
    carry = ep.env.eef_pos()[2]
    ep.move_to(np.r_[goal[:2], carry], GRIP_CLOSE, tol=0.02, max_steps=120)
    place = np.r_[goal[:2], PLACE_Z + rng.uniform(-0.01, 0.02)]
    ep.move_to(place, GRIP_CLOSE, tol=0.015)
    ep.hold(place, GRIP_OPEN, 8)
    ep.hold(place + np.array([0.0, 0.0, 0.12]), GRIP_OPEN, SETTLE_STEPS)


def _toss(ep: _Episode) -> None:
    """Swing fast and upwards towards the nearer outer edge of the start bin (away from the robot
    and the goal bin) and open the gripper mid-swing, once past the edge: the can is thrown out."""
    env, rng = ep.env, ep.rng
    raw = env.raw
    lo = raw.bin1_pos[:2] - raw.bin_size[:2] / 2
    hi = raw.bin1_pos[:2] + raw.bin_size[:2] / 2
    p = env.eef_pos()
    # outward edges: +x (far side of the table) and -y (side away from the goal bin)
    heading = 0.0 if hi[0] - p[0] < p[1] - lo[1] else -np.pi / 2
    if rng.random() < 0.25:  # sometimes the other edge
        heading = -np.pi / 2 - heading
    angle = heading + rng.uniform(-0.35, 0.35)
    direction = np.array([np.cos(angle), np.sin(angle), rng.uniform(0.2, 0.5)])
    margin = rng.uniform(0.0, 0.06)
    released = 0
    for _ in range(60):
        p = env.eef_pos()
        past = np.any(p[:2] < lo - margin) or np.any(p[:2] > hi + margin)
        released += int(past or released > 0)
        arm = np.concatenate([direction, ep.arm_action(p)[3:]])
        ep.act(arm, GRIP_OPEN if released else GRIP_CLOSE)
        if released >= 6 or ep.done:
            break
    ep.hold(env.eef_pos(), GRIP_OPEN, SETTLE_STEPS + 8)


def _drop(ep: _Episode) -> None:
    """Head for the goal bin and open the gripper part-way (over the gap or the start bin)."""
    env, rng = ep.env, ep.rng
    goal = env.bin_center(CAN_ID)
    start = env.eef_pos().copy()
    frac = rng.uniform(0.2, 0.5)
    waypoint = np.r_[start[:2] + frac * (goal[:2] - start[:2]), start[2]]
    ep.move_to(waypoint, GRIP_CLOSE, tol=0.02, max_steps=80)
    ep.hold(env.eef_pos(), GRIP_OPEN, 6)
    ep.hold(env.eef_pos() + np.array([0.0, 0.0, 0.05]), GRIP_OPEN, SETTLE_STEPS + 8)


def _wrong_bin(ep: _Episode) -> None:
    _good(ep, bin_id=int(ep.rng.choice([b for b in range(4) if b != CAN_ID])))


_FINISH = {"good": _good, "toss": _toss, "drop": _drop, "wrong_bin": _wrong_bin}


def record_demo(
    env: CanEnv,
    init_seed: int,
    mode: str,
    noise_seed: int,
    noise_std: float = NOISE_STD,
    trajectory_id: str | None = None,
) -> Trajectory:
    """Run the scripted expert in ``mode`` from task initialisation ``init_seed``.

    Returns obs[T, 23] (observation before each action), action[T, 7], the simulator's success label,
    and ``meta`` with ``mode``, ``init_seed``, ``noise_seed``, ``grasp_step`` (first step with the
    gripper closing), ``release_step`` (first step opening it again, or None) and ``can_location``.
    """
    if mode not in _FINISH:
        raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")
    rng = np.random.default_rng([int(noise_seed), MODES.index(mode)])
    ep = _Episode(env, init_seed, rng, noise_std)
    _grasp_prefix(ep)
    _FINISH[mode](ep)
    return Trajectory(
        trajectory_id or f"{mode}_{init_seed}_{noise_seed}",
        np.stack(ep.obs_log),
        np.stack(ep.act_log),
        success=env.is_success(),
        meta={
            "mode": mode,
            "init_seed": int(init_seed),
            "noise_seed": int(noise_seed),
            "grasp_step": ep.grasp_step,
            "release_step": ep.release_step,
            "can_location": env.can_location(),
        },
    )
