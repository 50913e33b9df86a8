"""Per-station limits: pairs per call and a token-bucket rate of pairs per second.

A station is who the call authenticates as: the token's station name (``--tokens``), else the
client certificate's subject (mutual TLS), else the peer address. Over the rate: RESOURCE_EXHAUSTED
(:class:`~qoq.server.exceptions.RateLimited`: slow down); a call that could never pass (more pairs than
``max_pairs_per_call`` or the burst): INVALID_ARGUMENT (:class:`~qoq.server.exceptions.CallTooLarge`: split
it). Nothing of a refused call is queued."""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import grpc

from qoq.indexer.errors import InvalidInput
from qoq.proto.ids import STATION_METADATA, station_name_problem

from .auth import bearer
from .exceptions import CallTooLarge, RateLimited


@dataclass(frozen=True)
class Limits:
    max_pairs_per_call: int = 0      # 0 = unlimited (a whole request is refused above it)
    rate: float = 0.0                # pairs/s per station (0 = unlimited)
    burst: float = 0.0               # bucket size (default: one second of rate, at least 64)


class _Bucket:
    __slots__ = ("tokens", "t")

    def __init__(self, tokens: float) -> None:
        self.tokens, self.t = tokens, time.monotonic()


def station_of(context: grpc.ServicerContext, tokens: "object | None" = None) -> str:
    """The caller's station name (see the module doc)."""
    if tokens is not None:
        name = tokens.station(bearer(context.invocation_metadata()) or "")
        if name:
            return f"token:{name}"
    auth = context.auth_context() or {}
    for key in ("x509_common_name", "x509_subject"):
        if auth.get(key):
            return f"cert:{auth[key][0].decode(errors='replace')}"
    return f"peer:{context.peer().rsplit(':', 1)[0]}"


def label_of(context: grpc.ServicerContext, key: str) -> str:
    """What a trajectory the call opens records as its station: ``key`` (:func:`station_of`, authenticated as far as
    the server's settings go), with the name the station gives itself (``qoq-station`` metadata) after a '/'. The
    name is a label, never a rate key: a station cannot slip its rate by naming itself anew."""
    claimed = [v for k, v in context.invocation_metadata() or () if k == STATION_METADATA]
    if not claimed:
        return key
    if len(claimed) > 1:  # (which one would count is anyone's guess: refused, as a bad one is)
        raise InvalidInput(f"metadata {STATION_METADATA} given {len(claimed)} times: name the station once")
    name = claimed[0] if isinstance(claimed[0], str) else ""
    why = station_name_problem(name)
    if why is not None:
        raise InvalidInput(f"metadata {STATION_METADATA}: {why}")
    return f"{key}/{name}"


class StationLimiter:
    def __init__(self, limits: Limits, tokens: "object | None" = None) -> None:
        self.limits, self.tokens = limits, tokens
        self._burst = limits.burst or max(64.0, limits.rate)
        if limits.rate and self._burst < 1:
            raise InvalidInput(f"--rate-burst {limits.burst:g} is below one pair: no call could ever pass")
        if limits.rate and limits.max_pairs_per_call > self._burst:
            raise InvalidInput(f"--max-pairs-per-call {limits.max_pairs_per_call} exceeds the rate limit's burst "
                               f"{self._burst:g}: larger calls could never pass; raise --rate-burst")
        self._buckets: dict[str, _Bucket] = {}
        self._lock = threading.Lock()

    @property
    def burst(self) -> float:
        """Pairs a station may send at once under the rate limit."""
        return self._burst

    @property
    def active(self) -> bool:
        return bool(self.limits.max_pairs_per_call or self.limits.rate)

    def station(self, context: grpc.ServicerContext) -> str:
        """The caller's station: the key its rate is charged to, and what a trajectory it opens records."""
        return station_of(context, self.tokens)

    def charge(self, key: str, n_pairs: int) -> None:
        """Account ``n_pairs`` to station ``key`` (:meth:`station`); raises :class:`RateLimited` over the
        rate, :class:`CallTooLarge` for a call no wait would let through."""
        lim = self.limits
        if lim.max_pairs_per_call and n_pairs > lim.max_pairs_per_call:
            raise CallTooLarge(f"{n_pairs} pairs in one call; this server takes at most {lim.max_pairs_per_call} "
                               "(--max-pairs-per-call): split the call")
        if not lim.rate:
            return
        if n_pairs > self._burst:  # (the bucket never holds more: retrying could not help)
            raise CallTooLarge(f"{n_pairs} pairs in one call; under its rate limit this server takes at most "
                              f"{self._burst:g} (the burst): split the call")
        with self._lock:
            b = self._buckets.get(key)
            if b is None:
                b = self._buckets[key] = _Bucket(self._burst)
            now = time.monotonic()
            b.tokens = min(self._burst, b.tokens + (now - b.t) * lim.rate)
            b.t = now
            if b.tokens < n_pairs:
                raise RateLimited(f"station {key.split(':', 1)[1]!r} is over its rate limit ({lim.rate:g} pairs/s, "
                                  f"burst {self._burst:g}): slow down")
            b.tokens -= n_pairs

    def refund(self, key: str, n_pairs: int) -> None:
        """Give back what :meth:`charge` took for a call the scorer then refused (a full queue, a bad pair):
        a retry after RESOURCE_EXHAUSTED must not find the station over its rate for pairs never queued."""
        if not self.limits.rate:
            return
        with self._lock:
            b = self._buckets.get(key)
            if b is not None:
                b.tokens = min(self._burst, b.tokens + n_pairs)
