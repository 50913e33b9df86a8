"""The gRPC server on ``grpc.aio``: one event-loop thread carries every stream's messages.

The sync server (server/app.py) holds a pool thread per open stream plus a reader thread, and each
pair crosses several of them (GIL hand-offs). Here ``ScoreStream`` is a coroutine: pairs are
decoded and queued (:meth:`LiveScorer.submit` never blocks) on the loop, and the results come
back with one ``call_soon_threadsafe`` per burst (a micro-batch) from the micro-batcher, which
wakes each stream with results in it once (no loop future or queue hop per pair). Every
other RPC is the sync servicer's method run in a thread pool (they block: featurizing, waiting
for a trajectory's queued pairs, re-ranking an archive), behind an adapter context that turns its ``abort`` into the
aio abort. Auth is the same token table (:class:`~qoq.server.auth.TokenAuth`) behind an aio
interceptor; health and reflection are their aio servicers.

:func:`start` returns an object with the interface of :class:`qoq.server.app.Running`.
"""
from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import threading
from collections import deque
from concurrent import futures
from typing import AsyncIterator

import grpc
from grpc_health.v1 import _async as aio_health
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from qoq.proto import ACCEPTED
from qoq.proto.qoq.v1 import qoq_pb2 as pb
from qoq.proto.qoq.v1 import qoq_pb2_grpc as pb_grpc

from .auth import TokenAuth, handler_like
from .errors import _abort, status_of
from .limits import label_of
from .exceptions import TooManyStreams, Unauthenticated
from .handlers import add_scoring_service
from .options import bind_error, max_rpcs, server_options
from .service import ScoringServicer, check_unknown, encode_score

log = logging.getLogger(__name__)

# every unary method of the service, from the proto: one added there is served here too (it was a list, which
# a new RPC would have missed -- UNIMPLEMENTED on the aio server alone)
_UNARY = tuple(m.name for m in pb.DESCRIPTOR.services_by_name["Scoring"].methods
               if not (m.client_streaming or m.server_streaming))


class _Aborted(Exception):
    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(details)
        self.code, self.details = code, details


class _SyncContext:
    """What the sync servicer methods use of a ``grpc.ServicerContext``, over an aio context."""

    def __init__(self, context: grpc.aio.ServicerContext) -> None:
        self._c = context

    def abort(self, code: grpc.StatusCode, details: str):
        raise _Aborted(code, details)

    def set_trailing_metadata(self, metadata) -> None:
        self._c.set_trailing_metadata(metadata)

    def code(self):
        return None

    def time_remaining(self):
        return self._c.time_remaining()

    def is_active(self) -> bool:
        return not self._c.done()

    def invocation_metadata(self):
        return self._c.invocation_metadata()

    def peer(self) -> str:
        return self._c.peer()

    def auth_context(self):
        return self._c.auth_context()


class _Relay:
    """Wakes streams on the loop when their scorer futures resolve on the micro-batcher's thread:
    one ``call_soon_threadsafe`` (one loop wake-up) per burst of results, e.g. a micro-batch, not per
    pair, and at most one wake-up per stream in it."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self._lock = threading.Lock()
        self._ready: list[_Outbox] = []   # non-empty: a drain is scheduled

    def notify(self, out: "_Outbox") -> None:  # any thread
        with self._lock:
            if out.queued:
                return
            out.queued = True
            self._ready.append(out)
            if len(self._ready) > 1:
                return
        try:
            self.loop.call_soon_threadsafe(self._drain)
        except RuntimeError:  # the loop is closed (shutdown)
            pass

    def _drain(self) -> None:  # the loop
        with self._lock:
            ready, self._ready = self._ready, []
            for out in ready:
                out.queued = False
        for out in ready:
            out.wake()


_EOF = object()


class _Outbox:
    """One stream's scorer futures in arrival order, how its request side ended (``end``: None while
    open, ``_EOF``, or the error to report once the results before it are sent), and the response side
    waiting for the oldest to resolve. ``queued``: in the relay's next drain (under the relay's lock)."""

    __slots__ = ("pending", "end", "queued", "closed", "_relay", "_waiter")

    def __init__(self, relay: _Relay) -> None:
        self.pending: deque[futures.Future] = deque()
        self.end: object = None
        self.queued = self.closed = False
        self._relay, self._waiter = relay, None

    def add(self, done: futures.Future) -> None:
        self.pending.append(done)
        done.add_done_callback(self._resolved)

    def _resolved(self, _done: futures.Future) -> None:  # any thread (committer, batcher, the loop)
        if not self.closed:
            self._relay.notify(self)

    def close(self) -> None:  # the loop: the stream ended; results still pending are dropped
        self.closed = True
        self.pending.clear()

    def finish(self, end: object) -> None:  # the loop
        self.end = end
        self.wake()

    def wake(self) -> None:  # the loop
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    async def wait(self) -> None:
        self._waiter = self._relay.loop.create_future()
        try:
            await self._waiter
        finally:
            self._waiter = None


def _close_after(step: futures.Future | None, gen) -> None:
    """Close a sync RerankArchive generator once its last ``next`` has returned. When the client
    cancels, that ``next`` is still running in the pool: closing the generator meanwhile raised
    "generator already executing", and grpc logged two tracebacks for the status it could not send."""
    if step is not None:
        futures.wait([step])
    try:
        gen.close()
    except Exception:  # noqa: BLE001 -- nobody is left to tell but the log
        log.exception("closing a RerankArchive job failed")


class AioScoringServicer(pb_grpc.ScoringServicer):
    def __init__(self, sync: ScoringServicer, pool: futures.ThreadPoolExecutor) -> None:
        """Construct on the server's event loop (AioRunning._start): results are relayed onto it."""
        self.sync, self.pool = sync, pool
        self._relay = _Relay(asyncio.get_running_loop())
        for name in _UNARY:
            setattr(self, name, functools.partial(self._unary, getattr(sync, name)))

    async def _unary(self, method, request, context):
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(self.pool, method, request, _SyncContext(context))
        except _Aborted as a:
            await context.abort(a.code, a.details)

    async def RerankArchive(self, request, context):
        gen = self.sync.RerankArchive(request, _SyncContext(context))
        end, step = object(), None
        try:
            while True:
                step = self.pool.submit(next, gen, end)
                item = await asyncio.wrap_future(step)
                if item is end:
                    return
                yield item
        except _Aborted as a:
            await context.abort(a.code, a.details)
        finally:  # (not awaited: a cancelled call's handler ends now, the chunk being scored finishes in the pool)
            self.pool.submit(_close_after, step, gen)

    async def ScoreStream(self, request_iterator: AsyncIterator[pb.Pair], context) -> AsyncIterator[pb.PairScore]:
        sync = self.sync
        try:
            sync.open_stream()
        except TooManyStreams as e:
            await context.abort(status_of(e), str(e))
        try:
            async with contextlib.aclosing(self._score_stream(request_iterator, context)) as scores:
                async for r in scores:  # (closed at once when this generator is: its reader and outbox go too)
                    yield r
        finally:
            sync.close_stream()

    async def _score_stream(self, request_iterator: AsyncIterator[pb.Pair], context) -> AsyncIterator[pb.PairScore]:
        sync = self.sync
        accept = sync.accept
        out = _Outbox(self._relay)
        await context.send_initial_metadata((ACCEPTED,))  # the stream is accepted (qoq.client.aio waits for this)

        async def read() -> None:
            try:
                station, guard = sync.limiter.station(context), sync.token_guard(context)
                label = label_of(context, station)
                async for p in request_iterator:
                    guard()
                    check_unknown(p)
                    out.add(accept((p,), station, label)[0])
                out.finish(_EOF)
            except Exception as e:  # noqa: BLE001 -- handed to the response side, after the results before it
                out.finish(e)
            finally:
                if out.end is None:  # cancelled, or a BaseException: never leave the response side waiting
                    out.finish(RuntimeError("the request side of the stream ended unexpectedly"))

        reader = asyncio.ensure_future(read())
        pending = out.pending
        try:
            while True:
                while pending and pending[0].done():
                    yield encode_score(pending.popleft().result())
                if not pending and out.end is not None:
                    if out.end is _EOF:
                        return
                    raise out.end
                await out.wait()
        except Exception as e:  # noqa: BLE001 -- domain errors -> status codes
            if isinstance(e, (grpc.RpcError, grpc.aio.AbortError)):
                raise
            try:
                _abort(_SyncContext(context), e)
            except _Aborted as a:
                await context.abort(a.code, a.details)
        finally:
            reader.cancel()
            out.close()  # results still pending (the stream ended early) are dropped


class AioTokenAuth(grpc.aio.ServerInterceptor):
    """:class:`~qoq.server.auth.TokenAuth` (same table, reload, rules) for the aio server."""

    def __init__(self, auth: TokenAuth) -> None:
        self.auth = auth

    async def intercept_service(self, continuation, handler_call_details):
        why = self.auth.denial(handler_call_details)
        handler = await continuation(handler_call_details)
        return handler if handler is None or why is None else _deny(handler, why)


def _deny(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    code = status_of(Unauthenticated(message))

    async def abort(_request, context):
        await context.abort(code, message)

    return handler_like(handler, abort)


class AioRunning:
    """The aio server on its own event-loop thread; the interface of :class:`qoq.server.app.Running`."""

    def __init__(self, scorer, cfg, creds, limiter, auth: TokenAuth | None, service: str) -> None:
        self.scorer, self.auth = scorer, auth
        self.loop = asyncio.new_event_loop()
        self.pool = futures.ThreadPoolExecutor(max_workers=cfg.max_workers, thread_name_prefix="qoq-rpc")
        self._thread = threading.Thread(target=self.loop.run_forever, name="qoq-aio", daemon=True)
        self._thread.start()
        try:
            self.server, self.port, self.health = self._call(self._start(cfg, creds, limiter, service))
        except BaseException:  # e.g. cannot bind: end the loop thread and pool (the caller closes the scorer)
            self._end_loop()
            self.pool.shutdown(wait=False)
            raise

    def _call(self, coro, timeout: float | None = 60.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    async def _start(self, cfg, creds, limiter, service):
        options = server_options(cfg)
        interceptors = [AioTokenAuth(self.auth)] if self.auth else []
        server = grpc.aio.server(interceptors=interceptors, options=options,
                                 maximum_concurrent_rpcs=max_rpcs(cfg))
        sync = self.servicer = ScoringServicer(self.scorer, limiter, self.auth, cfg.max_message_bytes,
                                               cfg.max_workers)
        add_scoring_service(AioScoringServicer(sync, self.pool), server)
        hs = aio_health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(hs, server)
        reflection.enable_server_reflection((service, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
        addr = f"{cfg.host}:{cfg.port}"
        try:
            port = server.add_secure_port(addr, creds) if creds is not None else server.add_insecure_port(addr)
        except RuntimeError as e:
            raise bind_error(addr, e, creds is not None) from None
        if port == 0:
            raise bind_error(addr, RuntimeError("port 0"), creds is not None)
        await server.start()

        async def not_serving() -> None:
            for name in ("", service):
                await hs.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)

        def tell(_why: str) -> None:  # (from any thread; none once the loop is closed: the server is gone)
            coro = not_serving()
            try:
                asyncio.run_coroutine_threadsafe(coro, self.loop)
            except RuntimeError:  # (the loop closed: stopped meanwhile)
                coro.close()
        self._tell = tell
        self.scorer.pairs.on_out_of_service.append(tell)  # (first: out of service from now on is told)
        for name in ("", service):
            await hs.set(name, health_pb2.HealthCheckResponse.SERVING)
        if self.scorer.pairs.broken is not None:  # (it went out before the hook: while the store opened, say)
            await not_serving()
        return server, port, hs

    def reload_tokens(self) -> bool:
        return self.auth.reload() if self.auth else False

    def open_streams(self) -> int:
        return self.servicer.open_streams

    async def _stop(self, grace: float | None) -> None:
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace)

    def stop(self, grace: float | None = 1.0) -> None:
        try:
            self._call(self._stop(grace), timeout=(grace or 0) + 30)
        finally:
            hooks = self.scorer.pairs.on_out_of_service
            if getattr(self, "_tell", None) in hooks:  # (the loop goes next: nothing to tell it after)
                hooks.remove(self._tell)
            self._end_loop()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.scorer.close()

    def _end_loop(self) -> None:
        """Stop the loop thread and close the loop (its selector and self-pipe: 3 fds per server otherwise),
        once the tasks left on it (streams' readers the stop cancelled) have run their cancellation: a loop
        stopped under them logged "Task was destroyed but it is pending!" for each."""
        if self._thread.is_alive():
            try:
                left = asyncio.run_coroutine_threadsafe(_drain(), self.loop).result(10)
            except Exception:  # noqa: BLE001 -- (a loop that cannot drain is stopped all the same)
                left = -1
            if left:
                log.warning("%s tasks of the aio server did not end within 5 s of its stop",
                            "some" if left < 0 else left)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=10)
        if not self._thread.is_alive():
            self.loop.close()


async def _drain(timeout: float = 5.0) -> int:
    """Cancel the loop's other tasks, wait for them, and close its async generators; the tasks left."""
    tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
    for t in tasks:
        t.cancel()
    pending = (await asyncio.wait(tasks, timeout=timeout))[1] if tasks else set()
    await asyncio.get_running_loop().shutdown_asyncgens()
    return len(pending)


__all__ = ["AioRunning"]
