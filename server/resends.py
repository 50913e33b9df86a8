"""Resends of a trajectory's steps, checked when they are submitted: a step sent again must carry the same
obs/action bits as the first time (a station retrying a pair whose score it did not see), else the call is
refused before anything of it is queued. Checked only at the commit, the steps pipelined after a mismatched
resend -- a second station recording under the same id, an id used again -- were queued as new and stored
behind the refusal: one trajectory of two recordings (a review). Run under the queue's lock alone (the aio
server calls ``submit`` on its event loop: waiting for the stored pairs' lock there stalled every stream)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from qoq.indexer.errors import InvalidInput

from .exceptions import of_pair
from .state import _Traj, pair_digests

Checked = Sequence[tuple[str, int, np.ndarray, np.ndarray]]


def check_resends(trajs: dict[str, _Traj], checked: Checked) -> None:
    """Refuse (InvalidInput) a call with a step sent before with other obs/action: a stored one (compared with
    its digest, ``_Traj.digests``), a queued one (``_Traj.pending``: its values) or one earlier in this call.
    A step below ``next_step`` is one or the other: its digest is appended before it leaves ``pending``."""
    sent: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}  # (new steps of this call)
    nexts: dict[str, int] = {}
    for tid, step, o, a in checked:
        t = trajs.get(tid)
        nxt = nexts.get(tid, t.next_step if t is not None else 0)
        if step >= nxt:  # (a new step; a gap was refused before)
            nexts[tid] = step + 1
            sent[(tid, step)] = (o, a)
            continue
        if (tid, step) in sent:
            first = sent[(tid, step)]
        elif t is not None and step < len(t.digests):
            if int(pair_digests(o[None], a[None])[0]) != t.digests[step]:
                raise of_pair(InvalidInput(
                    f"trajectory {tid} step {step} is already stored with another obs/action: is another station "
                    "recording under this trajectory id, or was the id used before? Nothing of this call was "
                    "added: record under a new trajectory id"), tid, step)
            continue
        elif t is not None and step in t.pending:
            first = (t.pending[step].obs, t.pending[step].action)
        else:  # (cannot be: left to the commit's check, as every resend was before)
            continue
        if first[0].tobytes() != o.tobytes() or first[1].tobytes() != a.tobytes():
            raise of_pair(InvalidInput(f"trajectory {tid} step {step} was already sent with another obs/action: is "
                                       "another station recording under this trajectory id? Nothing of this call "
                                       "was added: record under a new trajectory id"), tid, step)
