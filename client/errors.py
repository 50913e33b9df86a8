"""What a QoQ server's error says beyond its status code and message."""
from __future__ import annotations

import grpc

from qoq.proto import FAILED_STEP, FAILED_TRAJECTORY


def failed_pair(e: grpc.RpcError) -> tuple[str, int] | None:
    """``(trajectory_id, step)`` of the one pair a server's error is about (its trailing metadata, see the proto's
    "Failed pairs"), or None: an error about no single pair (a full queue, a server out of service, ...) or one
    named in the message alone (an invalid trajectory id, unknown fields). A ``ScorePairs`` call that failed on a
    named pair can be sent again without it and its trajectory's later steps."""
    md = dict(e.trailing_metadata() or ()) if hasattr(e, "trailing_metadata") else {}
    tid, step = md.get(FAILED_TRAJECTORY), md.get(FAILED_STEP)
    if tid is None or step is None:
        return None
    try:
        return (tid.decode() if isinstance(tid, bytes) else str(tid)), int(step)
    except (UnicodeDecodeError, ValueError):
        return None
