"""A thin Python client for ``qoq.v1.Scoring``: grpcio, protobuf and numpy only (no torch), so it
runs on a teleop station."""
from __future__ import annotations

import queue
import time
import weakref
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import grpc
import numpy as np

from qoq.proto.qoq.v1 import qoq_pb2 as pb
from qoq.proto.qoq.v1 import qoq_pb2_grpc as pb_grpc
from qoq.proto.ids import STATION_METADATA, station_name_problem
from qoq.proto.tlsfiles import certificates_problem, key_pair_problem

from .messages import (add_validation_request, nothing_in_flight, one_per_trajectory, pair_message, score_pairs_request,
                       validation_set)

if TYPE_CHECKING:
    from .resilient import ResilientStation

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
REPAGE = 5  # times a paged read starts again from its first page after a validation change cut it (ABORTED)
PAIRS_PAGE = 20_000  # stored pairs per GetTrajectory page (about 0.75 MB: under a 1 MB --max-message-mb)
STREAM_TIMEOUT = 4 * 3600.0   # deadline of one ScoreStream (one trajectory's recording)
RECONNECT_OPTIONS = [("grpc.initial_reconnect_backoff_ms", 100), ("grpc.min_reconnect_backoff_ms", 100),
                     ("grpc.max_reconnect_backoff_ms", 2000)]
KEEPALIVE_S = 20.0  # ping an open call's connection this often: a server that stops answering (a host gone, a
                    # partition, a frozen process) ends the call UNAVAILABLE after ~1.5x this, not at its deadline


def keepalive_options(every_s: float) -> list[tuple[str, object]]:
    """Client keepalive pings every ``every_s`` seconds while a call is open (0: none), each answered
    within half that (>= 1 s). The server accepts pings down to every 1 s (server/app.py)."""
    if not every_s:
        return []
    ms, wait = int(every_s * 1000), max(1000, int(every_s * 500))
    return [("grpc.keepalive_time_ms", ms), ("grpc.keepalive_timeout_ms", wait), ("grpc.http2.ping_timeout_ms", wait),
            ("grpc.http2.max_pings_without_data", 0)]


class StreamEnded(ConnectionError):
    """The server closed a ScoreStream (status OK) while scores were still expected."""


class StreamClosed(StreamEnded):
    """A pair was sent on a stream this client had closed (``close``/``finish``/``cancel``)."""

    def __init__(self, trajectory_id: str) -> None:
        super().__init__(f"trajectory {trajectory_id}: this stream was closed (close/finish/cancel) and takes no "
                         "new pairs; open a new one to go on")


def channel_settings(root_cert: str | Path | bytes | None, client_cert: str | Path | bytes | None,
                     client_key: str | Path | bytes | None, server_name: str | None, max_message_bytes: int,
                     keepalive: float = KEEPALIVE_S) -> tuple[list[tuple[str, object]], grpc.ChannelCredentials | None]:
    """Channel options and TLS credentials (None: plaintext) of :func:`connect` and the aio ``connect``."""
    options: list[tuple[str, object]] = [("grpc.max_receive_message_length", max_message_bytes),
                                         ("grpc.max_send_message_length", max_message_bytes), *RECONNECT_OPTIONS,
                                         *keepalive_options(keepalive)]
    if server_name:
        options.append(("grpc.ssl_target_name_override", server_name))
    if bool(client_cert) != bool(client_key):  # (grpc aborts the process on a certificate without its key)
        raise ValueError("a client certificate and its key go together (--tls-cert and --tls-key)")
    if root_cert is None and client_cert is None and not server_name:  # (a TLS name asks for TLS: never
        return options, None                                              #  plaintext, the token in the clear)
    bad = (certificates_problem(root_cert, "root certificate (--tls-root)")  # (bytes too: they waited for "no
           if root_cert is not None else None)                                 #  server answering")
    bad = bad or (key_pair_problem(client_cert, client_key, "client certificate (--tls-cert)", "client key (--tls-key)")
                  if client_cert else None)
    if bad:  # (grpc took them, then each call waited 10 s for "no server answering")
        raise ValueError(bad)
    read = lambda p: p if isinstance(p, bytes) else Path(p).read_bytes()  # noqa: E731
    return options, grpc.ssl_channel_credentials(read(root_cert) if root_cert is not None else None,  # None: system CAs
                                                 read(client_key) if client_key else None,
                                                 read(client_cert) if client_cert else None)


class TrajectoryStream:
    """One trajectory being recorded: ``send(obs, action)`` returns its running :class:`PairScore`.

    Pairs go over one ``ScoreStream`` call. ``send_async``/``receive`` pipeline several pairs. Errors are
    ``grpc.RpcError`` (``e.code()``, ``e.details()``; INVALID_ARGUMENT for a bad pair, UNAVAILABLE for a
    server gone) and :class:`StreamEnded`. An error ends the call: every later ``send``, ``receive`` or
    ``close`` of this stream raises it again, and a ``send`` after the stream was closed (``close``/``finish``/
    ``cancel``, also a ``close`` that raised) raises :class:`StreamClosed`; open a new one to go on, from
    ``get_trajectory(id).trajectory.n_pairs`` (or use :meth:`QoQClient.station`, which reconnects and
    resends by itself)."""

    def __init__(self, client: "QoQClient", trajectory_id: str, start_step: int = 0,
                 timeout: float | None = None, context: np.ndarray | None = None, station: str | None = None) -> None:
        self.client, self.trajectory_id, self.step = client, trajectory_id, start_step
        self.context = context  # (sent with step 0)
        self._q: queue.Queue = queue.Queue()
        self._outstanding = 0
        self._closed = False
        self._failed = False  # a read raised the call's error (or StreamEnded): the stream is over
        self._call = client.stub.ScoreStream(_requests(self._q), metadata=client.metadata_as(station),
                                             timeout=timeout or client.stream_timeout)
        # a stream dropped without close / cancel (an exception path outside ``with``), or open when its client
        # closes: its call held a server stream slot until the 4 h deadline, and grpc's request thread waited
        # on the queue for good (a hunt: 4 dropped streams locked a --workers 4 server). Collected, it half-closes:
        # what it sent is answered and stored, then the call ends; its client's close cancels it
        self._dropped = weakref.finalize(self, _half_close, self._q, self._call)
        client._streams.add(self)
        self.last: pb.PairScore | None = None

    def send_async(self, obs: Sequence[float], action: Sequence[float], step: int | None = None) -> int:
        if self._closed:  # (the pair was queued behind the end marker, never sent, and the server blamed)
            raise StreamClosed(self.trajectory_id)
        step = self.step if step is None else step
        self._q.put(pair_message(self.trajectory_id, step, obs, action, self.context))
        self.step = max(self.step, step + 1)
        self._outstanding += 1
        return step

    def receive(self) -> pb.PairScore:
        if self._outstanding <= 0:  # (it waited for a score that would never come, until the 4 h deadline)
            raise RuntimeError(nothing_in_flight(self.trajectory_id))
        try:
            self.last = next(self._call)
        except StopIteration:
            self._q.put(None)
            self._failed = True
            raise StreamEnded(f"trajectory {self.trajectory_id}: the server ended the stream with "
                              f"{self._outstanding} scores outstanding") from None
        except grpc.RpcError:
            self._q.put(None)  # the call is over: let grpc's request thread (blocked on the queue) end
            self._failed = True
            raise
        self._outstanding -= 1
        return self.last

    def send(self, obs: Sequence[float], action: Sequence[float], step: int | None = None) -> pb.PairScore:
        self.send_async(obs, action, step)
        while self._outstanding > 1:
            self.receive()
        return self.receive()

    def close(self) -> list[pb.PairScore]:
        """End the stream; returns the scores still in flight (none on a second call; raises the call's
        error, if any)."""
        if self._closed:
            return []
        self._closed = True
        self._q.put(None)
        rest = []
        while self._outstanding > 0:
            rest.append(self.receive())
        for _ in self._call:  # drain to the status
            pass
        self._dropped.detach()
        return rest

    def finish(self) -> pb.FinishTrajectoryResponse:
        """Close the stream, then ask for the final score, rank and budget membership."""
        self.close()
        return self.client.finish(self.trajectory_id)

    def __enter__(self) -> "TrajectoryStream":
        return self

    def cancel(self) -> None:
        self._closed = True
        _abandon(self._q, self._call)  # (the end marker, then the call's cancel)

    def __exit__(self, *exc) -> None:
        if exc[0] is not None:
            self.cancel()
        elif not self._failed:  # (left open, grpc's request thread and the server's stream slot stayed taken for good;
            self.close()        #  a call whose error the block has seen is over: not raised again on leaving it)


def _requests(q: queue.Queue) -> Iterator[pb.Pair]:
    """The call's requests, from the stream's queue (not a method: grpc's thread would hold the stream)."""
    while True:
        item = q.get()
        if item is None:
            return
        yield item


_DRAINING: set = set()  # calls of collected streams, kept until they end (grpc cancels a call it collects)


def _half_close(q: queue.Queue, call: grpc.Future) -> None:
    """A collected stream's end: what it sent is answered (and stored), then its call ends."""
    _DRAINING.add(call)
    call.add_done_callback(_DRAINING.discard)
    q.put(None)


def _abandon(q: queue.Queue, call: grpc.Call) -> None:
    q.put(None)
    call.cancel()


def station_name(name: str | None) -> str | None:
    """``name`` as a station's name for itself (``qoq-station`` metadata); ValueError for one the server refuses."""
    why = station_name_problem(name) if name is not None else None
    if why is not None:
        raise ValueError(why)
    return name


def bearer_token(token: str | None) -> str | None:
    """``token`` as sent (stripped: read from a file, a trailing newline failed every call); ValueError
    for one no HTTP/2 header can carry."""
    token = token.strip() if token else token
    if token and any(c.isspace() or ord(c) < 32 for c in token):
        raise ValueError("the token holds whitespace or control characters: it cannot be a bearer token")
    if token and not (token.isascii() and token.isprintable()):  # (grpc failed each call: INTERNAL)
        raise ValueError("the token holds characters other than printable ASCII: it cannot be a bearer token "
                         "(an HTTP/2 header value)")
    return token


def repage(e: grpc.RpcError, token: str, attempt: int) -> bool:
    """Whether a paged read cut by ``e`` starts again: a page after the first was ABORTED (the server's
    stored scores changed since the page before: a validation change) and tries are left."""
    return bool(token) and e.code() == grpc.StatusCode.ABORTED and attempt < REPAGE


def paged(fetch: Callable[[str], object], field: str) -> tuple[object, list]:
    """``(first reply, the items of every page)`` of a paged read (``fetch(page_token)``; ``field`` the
    replies' repeated field). A validation change between two pages replaces every stored score, and the
    server refuses the next page (ABORTED) rather than mix the two: the read starts again from the first
    page, at most :data:`REPAGE` times."""
    attempt = 0
    while True:
        token = ""
        try:
            first = r = fetch(token)
            out = list(getattr(r, field))
            while r.next_page_token:
                token = r.next_page_token
                r = fetch(token)
                out.extend(getattr(r, field))
            return first, out
        except grpc.RpcError as e:
            if not repage(e, token, attempt):
                raise
            attempt += 1


class ClientBase:
    """Channel, stub, bearer-token metadata and deadlines of this client and the asyncio one."""

    def __init__(self, channel: grpc.Channel, token: str | None = None, timeout: float | None = 30.0,
                 stream_timeout: float | None = STREAM_TIMEOUT, station: str | None = None) -> None:
        self.channel = channel
        self.stub = pb_grpc.ScoringStub(channel)
        token = bearer_token(token)
        self.metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self.station_name = station_name(station)
        if station:
            self.metadata += ((STATION_METADATA, station),)
        self.timeout = timeout
        self.stream_timeout = stream_timeout
        self._streams: weakref.WeakSet = weakref.WeakSet()  # open streams, ended when the client closes

    def _kw(self, timeout: float | None = None) -> dict:
        return {"metadata": self.metadata, "timeout": timeout or self.timeout}

    def metadata_as(self, station: str | None) -> tuple:
        """This client's metadata, naming the caller ``station`` (None: as the client does)."""
        if station is None:
            return self.metadata
        station_name(station)
        return tuple(m for m in self.metadata if m[0] != STATION_METADATA) + ((STATION_METADATA, station),)


class QoQClient(ClientBase):
    """Every call carries a deadline: ``timeout`` for unary calls, ``stream_timeout`` for a whole
    ``ScoreStream`` (a trajectory's recording), 3600 s for ``rerank`` unless given."""

    # ---- streaming -----------------------------------------------------------------------
    def open(self, trajectory_id: str, start_step: int = 0, timeout: float | None = None,
             context: np.ndarray | None = None, station: str | None = None) -> TrajectoryStream:
        """A stream of one trajectory's pairs from ``start_step``. ``context``: observations ``[C, D]`` recorded
        before its step 0 (a demo cut from a longer recording), sent with step 0 for a policy with history.
        ``station``: the name this stream's caller gives itself (as ``connect(station=...)`` does for every call:
        the server records it beside what it knows the caller as, ``TrajectoryScore.station``)."""
        return TrajectoryStream(self, trajectory_id, start_step, timeout, context, station)

    def station(self, trajectory_id: str, start_step: int = 0, **kw) -> "ResilientStation":
        """A :class:`~qoq.client.resilient.ResilientStation`: reconnects with backoff and resends
        unacknowledged pairs (idempotent on the server: trajectory id + step)."""
        from .resilient import ResilientStation

        return ResilientStation(self, trajectory_id, start_step, **kw)

    # ---- unary ---------------------------------------------------------------------------
    def score_pairs(self, pairs: Sequence[tuple[str, int, Sequence[float], Sequence[float]]],
                    timeout: float | None = None) -> list[pb.PairScore]:
        return list(self.stub.ScorePairs(score_pairs_request(pairs), **self._kw(timeout)).scores)

    def finish(self, trajectory_id: str) -> pb.FinishTrajectoryResponse:
        return self.stub.FinishTrajectory(pb.FinishTrajectoryRequest(trajectory_id=trajectory_id), **self._kw())

    def discard(self, trajectory_id: str, if_idle_over_s: float = 0.0) -> pb.DiscardTrajectoryResponse:
        """Throw a take away: it leaves the ranking and the budget for good; its id takes no new pairs.
        ``if_idle_over_s`` > 0: only if it is open, with no pair queued, idle over that many seconds as the
        server takes it (else FAILED_PRECONDITION, nothing changed)."""
        req = pb.DiscardTrajectoryRequest(trajectory_id=trajectory_id, if_idle_over_s=if_idle_over_s)
        return self.stub.DiscardTrajectory(req, **self._kw())

    def get_trajectory(self, trajectory_id: str, include_pairs: bool = False, page_size: int = 0,
                       page_token: str = "") -> pb.GetTrajectoryResponse:
        """A trajectory's score and rank; with ``include_pairs`` its stored pairs (``page_size`` of them
        after ``page_token``'s; 0: all, refused when they would not fit in one reply: see :meth:`stored_pairs`)."""
        req = pb.GetTrajectoryRequest(trajectory_id=trajectory_id, include_pairs=include_pairs, page_size=page_size,
                                      page_token=page_token)
        return self.stub.GetTrajectory(req, **self._kw())

    def stored_pairs(self, trajectory_id: str, page_size: int = PAIRS_PAGE) -> list[pb.StoredPair]:
        """All of a trajectory's stored pairs in step order, fetched page by page, all with the maxes of one
        validation state (see :func:`paged`)."""
        return paged(lambda token: self.get_trajectory(trajectory_id, True, page_size, token), "pairs")[1]

    def list_trajectories(self, top_n: int = 0, page_size: int = 0, page_token: str = "",
                          finished_only: bool = False) -> pb.ListTrajectoriesResponse:
        return self.stub.ListTrajectories(pb.ListTrajectoriesRequest(top_n=top_n, page_size=page_size, page_token=page_token,
                                                                     finished_only=finished_only), **self._kw())

    def ranking(self, top_n: int = 0, page_size: int = 500, finished_only: bool = False) -> list[pb.TrajectoryScore]:
        """The whole (or top-N) ranking, fetched page by page, all of one validation state (see :func:`paged`), each
        trajectory once."""
        return one_per_trajectory(paged(lambda token: self.list_trajectories(top_n, page_size, token, finished_only),
                                        "trajectories")[1])

    def add_validation(self, trajectory_id: str, obs: np.ndarray | None = None, action: np.ndarray | None = None,
                       which: str = "positive", stored: bool = False, validation_id: str = "",
                       context: np.ndarray | None = None) -> pb.ValidationResponse:
        """Add a trajectory to a validation set: its data (``obs[T, D]``, ``action[T, A]``) or, with
        ``stored=True``, a trajectory already in the server's pair store. ``context[C, D]``: for a demo cut out
        of a longer one (a QoQ zarr store's ``data/context``), the observations before ``obs[0]`` -- its first
        steps' history, as ``qoq index build`` gives them (without it they repeat ``obs[0]``)."""
        req = add_validation_request(trajectory_id, obs, action, which, stored, validation_id, context)
        return self.stub.AddValidation(req, **self._kw())

    def remove_validation(self, validation_id: str, which: str = "positive") -> pb.ValidationResponse:
        return self.stub.RemoveValidation(pb.RemoveValidationRequest(set=validation_set(which), validation_id=validation_id),
                                          **self._kw())

    def rerank(self, path: str, budget: int = 0, top_n: int = 0, obs_keys: Sequence[str] = (),
               on_progress: Callable[[pb.RerankProgress], None] | None = None,
               timeout: float | None = 3600.0) -> pb.RerankResult:
        req = pb.RerankArchiveRequest(path=str(path), budget=budget, top_n=top_n, obs_keys=list(obs_keys))
        result = None
        for u in self.stub.RerankArchive(req, metadata=self.metadata, timeout=timeout):
            if u.HasField("result"):
                # the last update: read on to the call's status. Returning here left the call to be
                # cancelled when collected, and the asyncio server then logged a traceback for it
                result = u.result
            elif on_progress:
                on_progress(u.progress)
        if result is None:
            raise RuntimeError("RerankArchive ended without a result")
        return result

    def info(self) -> pb.GetInfoResponse:
        return self.stub.GetInfo(pb.GetInfoRequest(), **self._kw())

    def close(self) -> None:
        for stream in list(self._streams):  # (the channel's close ends their calls, not grpc's request threads)
            stream.cancel()
        self.channel.close()

    def __enter__(self) -> "QoQClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def connect(addr: str, token: str | None = None, root_cert: str | Path | bytes | None = None,
            client_cert: str | Path | bytes | None = None, client_key: str | Path | bytes | None = None,
            server_name: str | None = None, timeout: float | None = 30.0,
            max_message_bytes: int = MAX_MESSAGE_BYTES, wait_ready: float | None = 10.0,
            keepalive: float = KEEPALIVE_S, station: str | None = None) -> QoQClient:
    """Connect to a QoQ server. TLS when ``root_cert`` (the CA to verify the server with) or a client
    certificate is given (``client_cert`` + ``client_key``: mutual TLS; without ``root_cert`` the
    system's CAs verify the server); ``token`` is sent as ``authorization: Bearer <token>`` on every call;
    ``timeout``: the deadline of each unary call (s); ``keepalive``: see :data:`KEEPALIVE_S`; ``station``: the
    name this station gives itself on every call (``qoq-station`` metadata: 1-64 printable ASCII characters, no
    '/'), which the server records with the takes it opens beside what it knows the caller as (its token's name,
    certificate or address: ``TrajectoryScore.station`` = ``token:alpha/cell-3``).

    ``wait_ready``: seconds to wait for the connection before raising ``ConnectionError`` (a server
    down, or speaking plaintext vs TLS the other way). A station that may boot before its server passes
    ``wait_ready=None`` (connect lazily) and streams through :meth:`QoQClient.station`, which waits
    with backoff for the server to come up."""
    bearer_token(token)  # (before the wait for the server)
    station_name(station)
    options, creds = channel_settings(root_cert, client_cert, client_key, server_name, max_message_bytes, keepalive)
    channel = grpc.secure_channel(addr, creds, options=options) if creds else grpc.insecure_channel(addr, options=options)
    if wait_ready:
        ready = grpc.channel_ready_future(channel)
        start = time.monotonic()
        end = start + wait_ready
        try:
            while True:  # (in 0.5 s steps: a Ctrl-C the kernel hands to another thread waited out all 10 s)
                try:
                    ready.result(timeout=max(0.0, min(0.5, end - time.monotonic())))
                    break
                except grpc.FutureTimeoutError:
                    now = time.monotonic()
                    if now >= end or now - start >= 1.0:  # (why: the wait said only "not answering", 10 s for
                        why = _why_not_ready(channel)         #  a refused handshake no wait mends)
                        if now >= end or handshake_refused(why):
                            waited = wait_ready if now >= end else round(now - start, 1)
                            raise not_answering(addr, waited, creds is not None, client_cert is not None, why) from None
        except BaseException:
            ready.cancel()
            channel.close()
            raise
    return QoQClient(channel, token, timeout, station=station)


def reach_hint(tls: bool, client_cert: bool = False) -> str:
    """Why a server may not answer: a server that is down looks the same as one speaking the other
    protocol (plaintext vs TLS) or refusing the certificate, so the hint names both."""
    mtls = (" Does it accept this client certificate (signed by the CA of its --tls-client-ca)?" if client_cert else
            " Does it require client certificates (qoq serve --tls-client-ca)? Then pass --tls-cert and --tls-key "
            "(connect(client_cert=..., client_key=...)).")
    return ("over TLS: is it up, not started with --insecure (plaintext only), and is its certificate "
            f"the one --tls-root / --server-name expect?{mtls}" if tls else
            "without TLS: is it up, and was it started with --insecure? (a TLS server needs --tls-root, or "
            "--tls-cert/--tls-key verified by the system CAs)")


def not_answering(addr: str, waited: float, tls: bool, client_cert: bool = False, why: str = "") -> ConnectionError:
    """No connection within ``waited`` s (see :func:`reach_hint`); ``why``: grpc's last error, if known."""
    last = f": {why[:300]}" if why else ""
    return ConnectionError(f"no QoQ server answering at {addr} within {waited}s{last} ({reach_hint(tls, client_cert)})")


TLS_REFUSALS = ("handshake failed", "hostname verification", "certificate_verify_failed")

# grpc's words for a server not reached (down, restarting, another address, a call cut by its stop), told from
# an UNAVAILABLE a server answered (out of service after a storage error: only its restart helps)
NOT_REACHED = ("failed to connect", "connection refused", "socket closed", "connection reset", "connection aborted",
               "stream removed", "cancelling all calls", "dns resolution", "deadline exceeded while waiting",
               "not answering")


def not_reached(why: str) -> bool:
    """Whether an UNAVAILABLE's details say the server was not reached (see :data:`NOT_REACHED`)."""
    return any(m in why.lower() for m in NOT_REACHED)


def handshake_refused(why: str) -> bool:
    """Whether grpc's error is the TLS handshake's refusal (a certificate not signed by --tls-root, another
    --server-name, TLS to a plaintext server) rather than a server that is down or restarting."""
    return any(m in why.lower() for m in TLS_REFUSALS)


def _why_not_ready(channel: grpc.Channel) -> str:
    """grpc's last connection error on ``channel`` (a call that does not wait for it), or "" when none."""
    try:
        pb_grpc.ScoringStub(channel).GetInfo(pb.GetInfoRequest(), timeout=1.0)
    except grpc.RpcError as e:
        return (e.details() or "").strip() if e.code() == grpc.StatusCode.UNAVAILABLE else ""
    return ""
