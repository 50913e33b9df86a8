"""Per-station bearer tokens (a server interceptor, reloadable) and TLS server credentials.

The tokens file is re-read when its mtime changes (checked at most every ``check_every`` seconds
on calls) and on :meth:`TokenAuth.reload` (``qoq serve`` calls it on SIGHUP), so a revoked token
stops working without a restart: new calls are refused by the interceptor, and an open ``ScoreStream``
ends UNAUTHENTICATED at its next pair (:meth:`TokenAuth.guard`; the interceptor sees a call only as it
starts, and a stream may stay open for hours). Replace the file atomically (write another, then ``mv``
it over): one caught half-written may parse as a table without some tokens. A file that no longer
parses keeps the previous table (logged); a file that is missing or holds no tokens denies every new
call (fail closed) and ends no open stream."""
from __future__ import annotations

import hashlib
import hmac
import logging
import os
import threading
import time
from pathlib import Path
from typing import Callable, Iterable

import grpc

from qoq.indexer.errors import InvalidInput

from .errors import status_of
from .exceptions import Unauthenticated
from .throttle import Throttle

log = logging.getLogger(__name__)
EXEMPT = ("/grpc.health.v1.Health/",)


def load_tokens(path: str | Path, allow_empty: bool = False) -> dict[str, str]:
    """``station_name token`` per line (blank lines and ``#`` comments skipped) -> {token: station}."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInput(f"{path}: no such tokens file" if not path.exists() else f"{path}: not a tokens file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InvalidInput(f"{path}: not a text file of 'station_name token' lines") from None
    out: dict[str, str] = {}
    for no, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            why = " (a '#' comment takes a whole line)" if len(parts) > 2 and parts[2].startswith("#") else ""
            raise InvalidInput(f"{path}:{no}: expected 'station_name token'{why}")
        station, token = parts
        if not (token.isascii() and token.isprintable()):  # (gRPC refuses such a header value: never usable)
            raise InvalidInput(f"{path}:{no}: the token of {station!r} must be printable ASCII (an HTTP/2 header "
                               "value); e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))'")
        if token in out:
            raise InvalidInput(f"{path}:{no}: token of {station!r} is also used by {out[token]!r}")
        out[token] = station
    if not out and not allow_empty:
        raise InvalidInput(f"{path}: no tokens")
    return out


def bearer(metadata: Iterable[tuple[str, object]] | None) -> str | None:
    """The bearer token of a call's metadata (None: no ``authorization: Bearer`` entry)."""
    for k, v in metadata or ():
        if k == "authorization" and isinstance(v, str) and v.lower().startswith("bearer "):
            return v[7:].strip()
    return None


def handler_like(handler: grpc.RpcMethodHandler, behaviour) -> grpc.RpcMethodHandler:
    """A method handler of the same streaming kind as ``handler`` that runs ``behaviour(request, context)``."""
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(behaviour)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(behaviour)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(behaviour)
    return grpc.unary_unary_rpc_method_handler(behaviour)


def _deny(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    code = status_of(Unauthenticated(message))

    def abort(_request, context: grpc.ServicerContext):
        context.abort(code, message)

    return handler_like(handler, abort)


def _mtime(path: Path) -> tuple[int, int, int] | None:
    """What identifies a version of the tokens file: a rewrite in the same clock tick still changes
    its size or inode (an atomic replace), so a revocation is never missed."""
    try:
        st = os.stat(path)
        return st.st_mtime_ns, st.st_size, st.st_ino
    except OSError:
        return None


REJECTED_EVERY_S = 10.0  # seconds between the lines about calls refused for their token


def _changes(old: dict[str, str], new: dict[str, str]) -> str:
    """``: added a; revoked b; new token for c`` (by station name) between two token tables (token -> name)."""
    def by_name(table: dict[str, str]) -> dict[str, set[str]]:
        out: dict[str, set[str]] = {}
        for token, name in table.items():
            out.setdefault(name, set()).add(token)
        return out
    a, b = by_name(old), by_name(new)  # (once each: a rescan per name took 2.4 s for 6,000 stations)
    was, now = set(a), set(b)
    rotated = sorted(n for n in was & now if a[n] != b[n])
    parts = [f"{what} {', '.join(names)}" for what, names in (("added", sorted(now - was)), ("revoked", sorted(was - now)),
                                                              ("new token for", rotated)) if names]
    return f" ({'; '.join(parts)})" if parts else " (no station changed)"


def _by_digest(tokens: dict[str, str]) -> dict[bytes, tuple[str, str]]:
    return {hashlib.sha256(t.encode()).digest(): (t, station) for t, station in tokens.items()}


class TokenAuth(grpc.ServerInterceptor):
    """Every call but health checks needs ``authorization: Bearer <token>`` of a known station."""

    def __init__(self, tokens: dict[str, str], path: str | Path | None = None, check_every: float = 1.0) -> None:
        self.tokens = dict(tokens)
        self._by_digest = _by_digest(self.tokens)
        self.path = Path(path) if path else None
        self.check_every = check_every
        self._seen = _mtime(self.path) if self.path else None
        self._checked = time.monotonic()
        self._lock = threading.Lock()
        self.version = 0  # bumped by every reload that replaced the table (see guard)
        self._rejected = Throttle(REJECTED_EVERY_S)  # (its own lock: a reload holding _lock must not stall refused calls)

    @classmethod
    def from_file(cls, path: str | Path, check_every: float = 1.0) -> "TokenAuth":
        return cls(load_tokens(path), path, check_every)

    def reload(self) -> bool:
        """Re-read the tokens file; returns whether the table changed hands."""
        if self.path is None:
            return False
        changed = None
        with self._lock:
            self._seen = _mtime(self.path)
            self._checked = time.monotonic()
            try:
                tokens = load_tokens(self.path, allow_empty=True) if self._seen is not None else {}
            except InvalidInput as e:
                log.error("tokens file not reloaded, keeping the previous %d tokens: %s", len(self.tokens), e)
                return False
            old, self.tokens, self._by_digest = self.tokens, tokens, _by_digest(tokens)
            self.version += 1
            if self._seen is None:  # (it said "reloaded 0 tokens": a removal looked like an empty file)
                log.warning("tokens file %s is gone: every station's token is revoked until it is back", self.path)
            else:
                changed = (old, tokens)
        if changed is not None:  # (the diff outside the lock: calls are checked meanwhile)
            log.warning("reloaded %d tokens from %s%s", len(changed[1]), self.path, _changes(*changed))
        return True

    def _maybe_reload(self) -> None:
        if self.path is None or time.monotonic() - self._checked < self.check_every:
            return
        self._checked = time.monotonic()
        if _mtime(self.path) != self._seen:
            self.reload()

    def station(self, token: str) -> str | None:
        """The station of ``token`` (None: not in the table). Looked up by the token's sha256 (its bits are what an
        attacker cannot steer, so the lookup's time tells nothing of a real token), then compared in constant time:
        O(1) in the table's size (a scan of 6,000 tokens cost 0.9 ms a call, twice a call with the stations)."""
        found = self._by_digest.get(hashlib.sha256(token.encode()).digest())
        if found is None or not hmac.compare_digest(found[0].encode(), token.encode()):
            return None
        return found[1]

    def guard(self, metadata: Iterable[tuple[str, object]] | None) -> Callable[[], None]:
        """A check for a long call (run per message of a stream): raises :class:`Unauthenticated` once the
        call's token is no longer in the table. It looks the token up on its first run and after each
        reload, so a message costs a clock read."""
        token = bearer(metadata) or ""
        seen = -1  # (a reload between the interceptor's check and this guard is not missed)

        def check() -> None:
            nonlocal seen
            self._maybe_reload()
            if self.version != seen:
                seen = self.version
                # (an empty table -- a missing file, or one caught truncated mid-rewrite -- refuses new calls
                #  but ends no stream: a rewrite in place would otherwise end every station's stream)
                if self.tokens and self.station(token) is None:
                    raise Unauthenticated("the call's token was revoked (it is no longer in the tokens file)")

        return check

    def denial(self, handler_call_details) -> str | None:
        """Why a call is refused (None: let it through) -- the one decision both servers' interceptors use."""
        if handler_call_details.method.startswith(EXEMPT):
            return None
        self._maybe_reload()
        token = bearer(handler_call_details.invocation_metadata)  # (the entry the stream guard watches too)
        if token is None:
            given = [v for k, v in handler_call_details.invocation_metadata or () if k == "authorization"]
            if given:  # (a bare token, "Token x", a bytes value: said so, not "missing")
                return ("malformed authorization metadata: expected 'authorization: Bearer <token>' (the word "
                        "Bearer, a space, then the token)")
            return "missing bearer token (metadata 'authorization: Bearer <token>')"
        if self.station(token) is None:
            self._say_rejected(handler_call_details.method)
            return "invalid token"
        return None

    def _say_rejected(self, method: str) -> None:
        """A line for a call refused for its token, at most one each REJECTED_EVERY_S seconds, which counts those
        refused since the line before (a station with a stale token retrying at 50 Hz wrote a line a call: 38 KB
        per 500 calls)."""
        say, held, since = self._rejected.tick()
        if not say:
            return
        if held:
            log.warning("rejected %d more calls with an unknown or revoked token in the %.0f s since the line before "
                        "(this one to %s)", held + 1, since, method)
        else:
            log.warning("rejected a call to %s with an unknown or revoked token", method)

    def intercept_service(self, continuation, handler_call_details):
        why = self.denial(handler_call_details)
        handler = continuation(handler_call_details)
        return handler if handler is None or why is None else _deny(handler, why)


def server_credentials(cert: str | Path, key: str | Path, client_ca: str | Path | None = None) -> grpc.ServerCredentials:
    """TLS with the server's cert/key; with ``client_ca`` clients must present a cert it signed (mTLS)."""
    try:
        pair = (Path(key).read_bytes(), Path(cert).read_bytes())
        ca = Path(client_ca).read_bytes() if client_ca else None
    except OSError as e:
        raise InvalidInput(f"cannot read TLS files: {e}") from e
    return grpc.ssl_server_credentials([pair], root_certificates=ca, require_client_auth=ca is not None)
