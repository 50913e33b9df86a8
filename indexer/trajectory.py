"""The unit of data QoQ works on: one demonstration as arrays of observations and actions."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidInput


@dataclass
class Trajectory:
    """One demonstration: ``obs[T, D]`` and ``action[T, A]`` (float32), plus its source id.

    ``success`` is the label when one is known (simulator or annotator), else ``None``.
    ``context``: observations ``[C, D]`` recorded before ``obs[0]`` when the trajectory was cut out of a
    longer one -- no pairs of their own, only the observation history of the first steps (a policy with
    history H sees them as it did in the whole recording). Zarr stores written by QoQ keep it.
    """

    trajectory_id: str
    obs: np.ndarray
    action: np.ndarray
    success: bool | None = None
    meta: dict = field(default_factory=dict)
    context: np.ndarray | None = None

    def __post_init__(self) -> None:
        with np.errstate(over="ignore"):  # (float64 past float32's range becomes inf: validate names it)
            for name in ("obs", "action", "context"):
                value = getattr(self, name)
                if value is None:
                    continue
                try:
                    setattr(self, name, np.ascontiguousarray(value, dtype=np.float32))
                except (ValueError, TypeError) as e:  # (ragged lists, strings: numpy's words, a traceback)
                    raise InvalidInput(f"trajectory {self.trajectory_id!r}: {name} is not an array of numbers "
                                       f"[T, dim] ({e})") from None

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def validate(self, obs_dim: int | None = None, action_dim: int | None = None) -> None:
        """Raise :class:`InvalidInput` naming the problem; return quietly if the data is usable."""
        tid = self.trajectory_id
        if not isinstance(tid, str) or not tid:
            raise InvalidInput(f"trajectory id must be a non-empty string, got {tid!r}")
        if self.obs.ndim != 2 or self.action.ndim != 2:
            raise InvalidInput(
                f"trajectory {tid}: obs and action must be 2-D [T, dim], "
                f"got obs {self.obs.shape} and action {self.action.shape}"
            )
        if len(self) == 0:
            raise InvalidInput(f"trajectory {tid} is empty (0 steps)")
        if not self.obs.shape[1] or not self.action.shape[1]:  # (a policy trained on nothing: loss 0 -> 0)
            raise InvalidInput(f"trajectory {tid}: obs dim {self.obs.shape[1]}, action dim {self.action.shape[1]}: "
                               "each step needs at least one observation and one action value")
        if self.obs.shape[0] != self.action.shape[0]:
            raise InvalidInput(
                f"trajectory {tid}: {self.obs.shape[0]} observations but {self.action.shape[0]} actions"
            )
        if obs_dim is not None and self.obs.shape[1] != obs_dim:
            raise InvalidInput(f"trajectory {tid}: obs dim {self.obs.shape[1]}, expected {obs_dim}")
        if action_dim is not None and self.action.shape[1] != action_dim:
            raise InvalidInput(
                f"trajectory {tid}: action dim {self.action.shape[1]}, expected {action_dim}"
            )
        if self.context is not None and (self.context.ndim != 2 or self.context.shape[1] != self.obs.shape[1]):
            raise InvalidInput(f"trajectory {tid}: context must be [C, {self.obs.shape[1]}] like obs, "
                               f"got {self.context.shape}")
        for name, arr in (("obs", self.obs), ("action", self.action), ("context", self.context)):
            if arr is None:
                continue
            bad = ~np.isfinite(arr)
            if bad.any():
                step = int(np.argwhere(bad)[0][0])
                raise InvalidInput(f"trajectory {tid}: {name} has NaN/Inf at step {step} (or a value past float32's "
                                   "range, 3.4e38)")


def validate_all(
    trajectories: list[Trajectory], obs_dim: int | None = None, action_dim: int | None = None
) -> None:
    if not trajectories:
        raise InvalidInput("no trajectories")
    seen: set[str] = set()
    for t in trajectories:
        t.validate(obs_dim, action_dim)
        if t.trajectory_id in seen:
            raise InvalidInput(f"duplicate trajectory id {t.trajectory_id!r}")
        seen.add(t.trajectory_id)
    dims = {(t.obs.shape[1], t.action.shape[1]) for t in trajectories}
    if len(dims) > 1:
        raise InvalidInput(f"trajectories disagree on (obs dim, action dim): {sorted(dims)}")


def validate_archive(trajectories: list[Trajectory], source: str | os.PathLike, obs_dim: int | None = None,
                     action_dim: int | None = None) -> None:
    """:func:`validate_all`, its error naming the archive ``source`` the trajectories were read from (a
    validation set and a negative set may both hold a demo_0)."""
    try:
        validate_all(trajectories, obs_dim, action_dim)
    except InvalidInput as e:
        raise InvalidInput(f"{source}: {e}") from None


TRAIN_LIMIT = 1e30  # |values| a training takes: float32 ends at 3.4e38


def check_trainable(trajectories: list[Trajectory], keep: np.ndarray | None = None, limit: float = TRAIN_LIMIT) -> None:
    """Refuse values beyond ``limit`` (finite float32 all the same): the normaliser sums a column over every
    pair and subtracts its mean, so 3e38 trained to NaN ("lower the learning rate") or, alone in its column,
    erased that dimension; 1e30 leaves room for sums over 1e8 pairs. ``keep`` (one bool per pair, the
    trajectories' pairs concatenated): the pairs trained on, whose actions count (observations all do: they
    make the windows of the kept pairs)."""
    start = 0
    for t in trajectories:
        kept = None if keep is None else keep[start : start + len(t)]
        start += len(t)
        for name, arr, row in (("obs", t.obs, "step"), ("action", t.action, "step"), ("context", t.context, "row")):
            if arr is None:
                continue
            big = np.abs(arr) > limit
            if name == "action" and kept is not None:
                big &= kept[:, None]
            if big.any():
                r, col = (int(i) for i in np.argwhere(big)[0])
                fix = "rescale the actions" if name == "action" else "rescale it or leave its key out (--obs-keys)"
                raise InvalidInput(f"trajectory {t.trajectory_id}: {name} column {col} holds {arr[r, col]:.3g} at "
                                   f"{row} {r}; training takes |values| up to {limit:.0e} (float32 ends at 3.4e+38, "
                                   f"and the normaliser's sums and the gradients would overflow): {fix}")
