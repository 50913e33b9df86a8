"""Server-side domain errors (mapped to status codes in :mod:`qoq.server.errors`, the one place)."""
from __future__ import annotations

from qoq.indexer.errors import QoQError


class QueueFull(Exception):
    """Back-pressure: the micro-batch queue is full (RESOURCE_EXHAUSTED)."""


class RateLimited(QueueFull):
    """A station sent more pairs (or bigger calls) than its limit allows (RESOURCE_EXHAUSTED)."""


class Aborted(QoQError):
    """A queued pair was dropped because an earlier step of its trajectory failed (ABORTED)."""


class PermissionDenied(QoQError):
    """A request names a server path outside the configured roots (PERMISSION_DENIED)."""


class Unauthenticated(Exception):
    """A call without a valid station token (UNAUTHENTICATED)."""


class StoreInUse(QoQError):
    """The pair store is open in another process (one server per store; raised at start-up)."""
