"""The one place where domain errors become gRPC status codes."""
from __future__ import annotations

import concurrent.futures
import errno
import functools
import inspect
import logging
from typing import Callable

import grpc

from qoq.indexer.errors import ConfigMismatch, CorruptArtefact, EmptyIndex, InvalidInput, NotFound
from qoq.proto import FAILED_STEP, FAILED_TRAJECTORY

from .exceptions import Aborted, NotIdle, PermissionDenied, QueueFull, Unauthenticated, Unavailable
from .throttle import Throttle

log = logging.getLogger(__name__)

STATUS: list[tuple[type[BaseException], grpc.StatusCode]] = [
    (Unauthenticated, grpc.StatusCode.UNAUTHENTICATED),
    (InvalidInput, grpc.StatusCode.INVALID_ARGUMENT),
    (PermissionDenied, grpc.StatusCode.PERMISSION_DENIED),
    (EmptyIndex, grpc.StatusCode.FAILED_PRECONDITION),
    (ConfigMismatch, grpc.StatusCode.FAILED_PRECONDITION),
    (NotIdle, grpc.StatusCode.FAILED_PRECONDITION),
    (NotFound, grpc.StatusCode.NOT_FOUND),
    (CorruptArtefact, grpc.StatusCode.DATA_LOSS),
    (QueueFull, grpc.StatusCode.RESOURCE_EXHAUSTED),       # RateLimited too
    (Aborted, grpc.StatusCode.ABORTED),
    (Unavailable, grpc.StatusCode.UNAVAILABLE),
    (concurrent.futures.TimeoutError, grpc.StatusCode.DEADLINE_EXCEEDED),
    (TimeoutError, grpc.StatusCode.DEADLINE_EXCEEDED),
]


DISK_FULL = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG)  # (EFBIG: a file-size limit)


def _disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in DISK_FULL


DISK_FULL_EVERY_S = 10.0  # seconds between the lines about calls refused for a full disk
_disk_full_said = Throttle(DISK_FULL_EVERY_S)


def say_disk_full(e: OSError) -> None:
    """A line for a call refused for a full disk, at most one each DISK_FULL_EVERY_S seconds, counting the calls since
    the line before (every station's retry wrote one, beside a line for each window it could not rebuild)."""
    say, held, since = _disk_full_said.tick()
    if say:
        more = f" ({held + 1} calls refused for it in the {since:.0f} s since the line before)" if held else ""
        log.error("the store's disk is full: %s%s", e, more)


def status_of(e: BaseException) -> grpc.StatusCode:
    if _disk_full(e):  # (INTERNAL, which stations do not retry: the pair was not stored and may be sent again
        return grpc.StatusCode.RESOURCE_EXHAUSTED  # once there is room)
    for cls, code in STATUS:
        if isinstance(e, cls):
            return code
    return grpc.StatusCode.INTERNAL


MAX_DETAILS = 2048  # UTF-8 bytes: details travel in trailers, percent-encoded where not ASCII (16 KiB for all
#                     metadata; over it the client gets RESOURCE_EXHAUSTED "metadata size exceeds hard limit")


def details_of(message: str) -> str:
    raw = message.encode()
    if len(raw) <= MAX_DETAILS:
        return message
    n_head, n_tail = MAX_DETAILS - 100, 40  # (100: the tail and the note fit under MAX_DETAILS)
    head, tail = raw[:n_head].decode(errors="ignore"), raw[-n_tail:].decode(errors="ignore")
    return f"{head} ... ({len(raw) - n_head - n_tail} bytes cut) ... {tail}"


MAX_ID_BYTES = 1024  # a failed pair's id in trailing metadata at most (one too long to name is named in the message)


def pair_metadata(e: BaseException) -> tuple[tuple[str, str | bytes], ...]:
    """The trailing metadata naming the one pair ``e`` is about (:func:`~qoq.server.exceptions.of_pair`), or none."""
    pair = getattr(e, "pair", None)
    if pair is None:
        return ()
    tid = pair[0].encode()
    return ((FAILED_TRAJECTORY, tid), (FAILED_STEP, str(pair[1]))) if len(tid) <= MAX_ID_BYTES else ()


def _abort(context: grpc.ServicerContext, e: Exception) -> None:
    code = status_of(e)
    named = pair_metadata(e)
    if named:
        context.set_trailing_metadata(named)
    if _disk_full(e):
        say_disk_full(e)
        full = "a file of its store reached its size limit" if e.errno == errno.EFBIG else "the server's disk is full"
        context.abort(code, details_of(f"{full} ({e}): the pair(s) this error answers were not "
                                       "stored (those answered before it were); send them again once there is room"))
    if code is grpc.StatusCode.INTERNAL:
        log.exception("internal error in an RPC")
        context.abort(code, details_of(f"internal error: {type(e).__name__}: {e}"))
    context.abort(code, details_of(str(e)))


def rpc(fn: Callable) -> Callable:
    """Decorate a servicer method (unary or response-streaming): domain errors -> status codes."""
    if inspect.isgeneratorfunction(fn):
        @functools.wraps(fn)
        def gen(self, request, context):
            try:
                yield from fn(self, request, context)
            except Exception as e:
                if isinstance(e, grpc.RpcError) or context.code() is not None:
                    raise
                _abort(context, e)
        return gen

    @functools.wraps(fn)
    def unary(self, request, context):
        try:
            return fn(self, request, context)
        except Exception as e:
            if isinstance(e, grpc.RpcError) or context.code() is not None:
                raise
            _abort(context, e)
    return unary
