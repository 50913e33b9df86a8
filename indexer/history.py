"""Observation histories: a policy with history H sees the last H observations of the same
trajectory, the first observation repeated before step 0. Training, offline scoring and
streaming all build windows here so they agree exactly."""
from __future__ import annotations

import numpy as np


def windows(obs: np.ndarray, history: int, context: np.ndarray | None = None) -> np.ndarray:
    """``obs[T, D]`` -> ``[T, H, D]`` where row t holds obs[t-H+1 .. t] (clamped at 0). ``context``:
    observations recorded before ``obs[0]`` (a cropped trajectory's earlier part), which the first
    windows reach back into as they would have in the whole trajectory."""
    if history < 1:
        raise ValueError("history must be >= 1")
    lead = 0
    if context is not None and len(context) and history > 1:
        ctx = context[-(history - 1):]
        obs, lead = np.concatenate([ctx, obs]), len(ctx)
    t = np.arange(lead, obs.shape[0])[:, None] + np.arange(-history + 1, 1)[None, :]
    return obs[np.clip(t, 0, None)]


class StreamWindow:
    """The rolling window of one trajectory that is being recorded pair by pair. ``context``: observations
    recorded before its step 0 (as :func:`windows` takes them), which its first windows reach back into."""

    def __init__(self, history: int, context: np.ndarray | None = None) -> None:
        self.history = history
        self._buf: np.ndarray | None = None
        if context is not None and len(context) and history > 1:
            ctx = np.asarray(context, dtype=np.float32)[-(history - 1):]
            # H rows: the first is dropped by the first push; short contexts repeat their first row (as windows())
            self._buf = np.concatenate([np.repeat(ctx[:1], history - len(ctx), axis=0), ctx])

    def push(self, obs: np.ndarray) -> np.ndarray:
        """Append one observation and return the current ``[H, D]`` window (a copy)."""
        obs = np.asarray(obs, dtype=np.float32)
        if self._buf is None:
            self._buf = np.repeat(obs[None], self.history, axis=0)
        else:
            self._buf = np.concatenate([self._buf[1:], obs[None]], axis=0)
        return self._buf.copy()
