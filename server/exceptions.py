"""Server-side domain errors (mapped to status codes in :mod:`qoq.server.errors`, the one place)."""
from __future__ import annotations

from typing import TypeVar

from qoq.indexer.errors import InvalidInput, QoQError

E = TypeVar("E", bound=BaseException)


def of_pair(e: E, trajectory_id: str, step: int) -> E:
    """``e``, marked as about one pair: the status names it in trailing metadata (:func:`qoq.server.errors.pair_metadata`)."""
    e.pair = (trajectory_id, int(step))  # type: ignore[attr-defined]
    return e


class QueueFull(Exception):
    """Back-pressure: the micro-batch queue is full (RESOURCE_EXHAUSTED)."""


class RateLimited(QueueFull):
    """A station sent more pairs (or bigger calls) than its limit allows (RESOURCE_EXHAUSTED)."""


class TooManyStreams(QueueFull):
    """Every stream slot (``--workers``) is taken (RESOURCE_EXHAUSTED: retry once one ends). Other calls keep
    slots of their own: with every slot a stream, GetInfo, FinishTrajectory and health checks were refused too."""


class CallTooLarge(InvalidInput):
    """A call with more pairs than this server ever takes in one (its queue, --max-pairs-per-call, the
    rate limit's burst): INVALID_ARGUMENT, since a retry could never pass -- split the call."""


class Aborted(QoQError):
    """A queued pair was dropped because an earlier step of its trajectory failed, or a page token was cut
    from stored scores a validation change has since replaced (ABORTED)."""


class NotIdle(QoQError):
    """A conditional DiscardTrajectory (``if_idle_over_s``) of a take that is finished, has pairs queued or got
    one too recently (FAILED_PRECONDITION: nothing changed)."""


class Unavailable(QoQError):
    """The scorer took itself out of service after a failure past a durable append (UNAVAILABLE: the
    stored pairs are safe; after a restart a resent pair is recognised as stored)."""


class StoreGone(Unavailable):
    """The store's folder (or its lock file) was removed or replaced while the server ran: nothing more
    can be kept there (its log segment is an unlinked file), so the scorer stops (UNAVAILABLE)."""


class PermissionDenied(QoQError):
    """A request names a server path outside the configured roots (PERMISSION_DENIED)."""


class Unauthenticated(Exception):
    """A call without a valid station token (UNAUTHENTICATED)."""


class StoreInUse(QoQError):
    """The pair store is open in another process (one server per store; raised at start-up)."""
