"""A small robomimic-style wrapper around robosuite's ``PickPlaceCan`` (Panda, OSC_POSE, low-dim only).

The observation is the robomimic 23-dim low-dim vector in a fixed order::

    object (14)          Can_pos 3, Can_quat 4 (xyzw), Can_to_robot0_eef_pos 3, Can_to_robot0_eef_quat 4
    robot0_eef_pos (3)
    robot0_eef_quat (4)
    robot0_gripper_qpos (2)

robosuite 1.5's own ``object-state`` concatenates the same 14 numbers in another order (relative pose
first), so the vector is assembled from the individual keys here. Actions are 7-D OSC_POSE deltas in
[-1, 1] (dpos scaled to 5 cm, drot to 0.5 rad per step, gripper -1 open / +1 close).
"""
from __future__ import annotations

import logging
from typing import Any

import numpy as np

OBS_DIM = 23
ACTION_DIM = 7


def policy_kwargs(policy: str, width: int, history: int) -> dict:
    """A built-in policy's shape for this env's low-dim obs and actions (``width``: the transformer's d_model,
    else the hidden width; its ff is 4 x width, the default)."""
    return {"obs_dim": OBS_DIM, "action_dim": ACTION_DIM, "history": history,
            ("d_model" if policy == "transformer" else "hidden"): width}
HORIZON = 400
CONTROL_FREQ = 20
OBS_KEYS = (
    "Can_pos",
    "Can_quat",
    "Can_to_robot0_eef_pos",
    "Can_to_robot0_eef_quat",
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
)
CAN_ID = 3  # robosuite's object_to_id["can"]: index into the four compartments of bin2

# Messages robosuite logs on every import about optional extras we do not use.
_IMPORT_NOISE = (
    "Could not import robosuite_models",
    "Could not load the mink-based whole-body IK",
    "No private macro file found",
    "It is recommended to use a private macro file",
    "To setup, run: python",
)


class _DropImportNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return not any(m in msg for m in _IMPORT_NOISE)


def import_robosuite():
    """Import robosuite without its optional-extra warnings and INFO chatter; real warnings stay."""
    logger = logging.getLogger("robosuite_logs")
    if not any(isinstance(f, _DropImportNoise) for f in logger.filters):
        logger.addFilter(_DropImportNoise())
    import robosuite

    logger.setLevel(logging.WARNING)  # robosuite sets INFO at import ("Loading controller configuration...")
    return robosuite


class CanEnv:
    """One reusable ``PickPlaceCan`` env; ``reset(seed)`` reproduces task initialisation ``seed``."""

    task = "can"

    def __init__(self, seed: int | None = None, horizon: int = HORIZON) -> None:
        suite = import_robosuite()
        controller = suite.load_composite_controller_config(robot="Panda")  # BASIC with OSC_POSE delta arm
        self.horizon = int(horizon)
        self._env = suite.make(
            "PickPlaceCan",
            robots="Panda",
            controller_configs=controller,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=False,
            control_freq=CONTROL_FREQ,
            horizon=self.horizon,
            ignore_done=True,  # we count steps ourselves
            hard_reset=False,  # a hard reset reloads the XML (~3 s); a soft one takes milliseconds
        )
        self._robot = self._env.robots[0]
        self._eef_site = self._robot.eef_site_id["right"]
        self._can_body = self._env.obj_body_id["Can"]
        self.t = 0
        self.init_seed: int | None = None
        self._seed = seed
        self._episodes = 0

    # ------------------------------------------------------------------ episode API
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset to task initialisation ``seed`` (robosuite samples placement and joint noise from
        ``np.random``; the global state is seeded for the reset and restored afterwards)."""
        if seed is None:
            seed = (self._seed or 0) * 1_000_003 + self._episodes
        self._episodes += 1
        state = np.random.get_state()
        try:
            np.random.seed(int(seed) % 2**32)
            raw = self._env.reset()
        finally:
            np.random.set_state(state)
        self.init_seed = int(seed)
        self.t = 0
        # robosuite 1.5 quirk: the Can->eef relative pose reads zeros in the reset observation (its
        # cache entry for the gripper pose is not ready yet); compute the vector ourselves.
        return self._obs(raw)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Apply one 7-D action (clipped to [-1, 1]); ``done`` is True at the horizon."""
        a = np.asarray(action, dtype=np.float64).reshape(ACTION_DIM)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has NaN/Inf at step {self.t}: {a}")
        a = np.clip(a, -1.0, 1.0)
        raw, _, _, _ = self._env.step(a)
        self.t += 1
        return self._obs(raw), self.t >= self.horizon

    def is_success(self) -> bool:
        """robosuite's own check: Can in its bin2 compartment and the gripper away from it."""
        return bool(self._env._check_success())

    def close(self) -> None:
        self._env.close()

    # ------------------------------------------------------------------ privileged state
    @property
    def raw(self) -> Any:
        """The wrapped robosuite env (for experts and tests)."""
        return self._env

    def can_pos(self) -> np.ndarray:
        return np.array(self._env.sim.data.body_xpos[self._can_body])

    def eef_pos(self) -> np.ndarray:
        return np.array(self._env.sim.data.site_xpos[self._eef_site])

    def eef_mat(self) -> np.ndarray:
        """Rotation matrix of the controller's eef site (the frame OSC acts on)."""
        return np.array(self._env.sim.data.site_xmat[self._eef_site]).reshape(3, 3)

    def bin_center(self, bin_id: int = CAN_ID) -> np.ndarray:
        """Centre (x, y, floor z) of compartment ``bin_id`` of the goal bin (3 is the Can's)."""
        return np.array(self._env.target_bin_placements[bin_id])

    def can_location(self) -> str:
        """Where the Can is: ``gripper`` (held/near the eef), ``target_bin``, ``wrong_bin`` (another
        compartment of the goal bin), ``start_bin``, or ``out_of_workspace`` (anywhere else: floor,
        table edge, thrown away)."""
        env = self._env
        p = self.can_pos()
        if np.linalg.norm(self.eef_pos() - p) < 0.05 and p[2] > env.bin2_pos[2] + 0.1:
            return "gripper"
        for b in range(4):
            if not env.not_in_bin(p, b):
                return "target_bin" if b == CAN_ID else "wrong_bin"
        lo, hi = env.bin1_pos[:2] - env.bin_size[:2] / 2, env.bin1_pos[:2] + env.bin_size[:2] / 2
        if np.all(p[:2] > lo) and np.all(p[:2] < hi) and env.bin1_pos[2] < p[2] < env.bin1_pos[2] + 0.1:
            return "start_bin"
        return "out_of_workspace"

    # ------------------------------------------------------------------ helpers
    def _obs(self, raw: dict) -> np.ndarray:
        can_pos = np.asarray(raw["Can_pos"], dtype=np.float64)
        can_quat = np.asarray(raw["Can_quat"], dtype=np.float64)
        eef_pos = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
        eef_quat = np.asarray(raw["robot0_eef_quat"], dtype=np.float64)
        rel_pos, rel_quat = _rel_pose(can_pos, can_quat, eef_pos, eef_quat)
        parts = (can_pos, can_quat, rel_pos, rel_quat, eef_pos, eef_quat, raw["robot0_gripper_qpos"])
        return np.concatenate([np.asarray(x, dtype=np.float32).ravel() for x in parts])


def _rel_pose(obj_pos, obj_quat, eef_pos, eef_quat) -> tuple[np.ndarray, np.ndarray]:
    """Object pose in the eef frame, as robosuite's ``Can_to_robot0_eef_{pos,quat}`` sensors define it
    (robosuite 1.5 evaluates those sensors before ``Can_pos``, so its own values lag one step)."""
    from robosuite.utils import transform_utils as T

    world_in_eef = T.pose_inv(T.pose2mat((eef_pos, eef_quat)))
    rel = T.pose_in_A_to_pose_in_B(T.pose2mat((obj_pos, obj_quat)), world_in_eef)
    pos, quat = T.mat2pose(rel)
    return pos, quat


def make_env(task: str = "can", seed: int | None = None, horizon: int = HORIZON) -> CanEnv:
    """Build the evaluation env for ``task`` (only ``"can"``); construction takes a few seconds."""
    if task.lower() not in ("can", "pickplacecan"):
        raise ValueError(f"unknown task {task!r}; only 'can' is supported")
    return CanEnv(seed=seed, horizon=horizon)
