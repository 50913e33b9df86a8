"""The request messages every client builds (the blocking one, the asyncio one, the resilient station) and the
checks on what goes into them: real numbers only, one length for obs and action."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from qoq.proto.qoq.v1 import qoq_pb2 as pb

SETS = {"positive": pb.POSITIVE, "negative": pb.NEGATIVE}


def validation_set(which: str) -> int:
    """The proto enum of a validation set's name; ValueError naming both for another (``'pos'`` was a bare
    KeyError)."""
    try:
        return SETS[which]
    except (KeyError, TypeError):
        raise ValueError(f"which={which!r}: the validation set is 'positive' or 'negative'") from None


def one_per_trajectory(entries: Sequence[pb.TrajectoryScore]) -> list[pb.TrajectoryScore]:
    """A paged ranking with each trajectory once: one whose score changed between two pages (an open one changes
    with every pair) could be listed on both, with two ranks; the first listing is kept."""
    seen: set[str] = set()
    return [e for e in entries if not (e.trajectory_id in seen or seen.add(e.trajectory_id))]


def nothing_in_flight(trajectory_id: str) -> str:
    return (f"trajectory {trajectory_id}: receive() with nothing in flight (every pair sent has its score): "
            "no score would come")


def most_in_flight(info: pb.GetInfoResponse) -> int | None:
    """The most pairs one trajectory may keep in flight on a server: half its queue (one trajectory may hold no
    more of it than the room left beside it; more is refused as back-pressure). None: the server does not say."""
    return max(1, info.max_queue // 2) if info.max_queue else None


def floats(x: object) -> list[float]:
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":  # (complex kept its real part, strings were parsed as numbers)
        raise ValueError(f"obs and action must be real numbers, got an array of dtype {a.dtype}")
    return a.astype(np.float32, copy=False).reshape(-1).tolist()


def pair_message(trajectory_id: str, step: int, obs: Sequence[float], action: Sequence[float],
                 context: np.ndarray | None = None) -> pb.Pair:
    """``context``: observations ``[C, D]`` before step 0 (sent with step 0 alone: ``Pair.context``)."""
    p = pb.Pair(trajectory_id=trajectory_id, step=step, obs=floats(obs), action=floats(action))
    if context is not None and step == 0:
        p.context.extend(context_floats(context, p.obs))
    return p


def context_floats(context: object, obs: Sequence[float]) -> list[float]:
    """A context's values, flattened, after a check that they are whole observations of ``obs``'s length."""
    c = floats(context)
    if len(obs) and len(c) % len(obs):
        raise ValueError(f"a context of {len(c)} values is not a whole number of observations of {len(obs)}")
    return c


def score_pairs_request(pairs: Sequence[tuple[str, int, Sequence[float], Sequence[float]]]) -> pb.ScorePairsRequest:
    out = []
    for i, (t, s, o, a) in enumerate(pairs):
        if not isinstance(t, (str, bytes)) or isinstance(s, (str, bytes)):  # (protobuf's "bad argument type")
            raise ValueError(f"pair {i}: want (trajectory_id: str, step: int, obs, action), got ({t!r}, {s!r}, ...)")
        out.append(pair_message(t, s, o, a))
    return pb.ScorePairsRequest(pairs=out)


def add_validation_request(trajectory_id: str, obs: np.ndarray | None, action: np.ndarray | None, which: str,
                           stored: bool, validation_id: str,
                           context: np.ndarray | None = None) -> pb.AddValidationRequest:
    req = pb.AddValidationRequest(set=validation_set(which), validation_id=validation_id)
    if stored:
        if context is not None:
            raise ValueError(f"validation trajectory {trajectory_id!r}: a stored trajectory brings its own "
                             "observations; context goes with obs and action")
        req.stored_trajectory_id = trajectory_id
    else:
        o, a = np.asarray(obs, np.float32), np.asarray(action, np.float32)
        if o.ndim != 2 or a.ndim != 2 or len(o) != len(a):
            raise ValueError(f"validation trajectory {trajectory_id!r}: obs and action must be arrays [T, D] and [T, A] "
                             f"of one length T, got shapes {o.shape} and {a.shape}")
        c = np.zeros((0, o.shape[1]), np.float32) if context is None else np.asarray(context, np.float32)
        if c.ndim != 2 or c.shape[1] != o.shape[1]:
            raise ValueError(f"validation trajectory {trajectory_id!r}: context must be an array [C, D] of the obs' "
                             f"D = {o.shape[1]}, got shape {c.shape}")
        req.trajectory.CopyFrom(pb.TrajectoryData(trajectory_id=trajectory_id, n_steps=len(o), obs_dim=o.shape[1],
                                                  obs=o.reshape(-1).tolist(), action_dim=a.shape[1],
                                                  action=a.reshape(-1).tolist(), context_steps=len(c),
                                                  context=c.reshape(-1).tolist()))
    return req
