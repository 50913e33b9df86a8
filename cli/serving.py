"""Serving subcommands: ``qoq serve`` (the gRPC server) and ``qoq stream`` (replay demos as teleop stations
would; imports no torch), and the client options and connection ``qoq top`` (cli/top.py) shares."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time

from . import connection
from .argtypes import host, nonneg_float, nonneg_int, obs_keys, port, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("serve", help="serve live scoring over gRPC")
    s.add_argument("--index", required=True, help="validation index directory (qoq index build)")
    s.add_argument("--store", required=True, help="pair store directory (created when missing)")
    s.add_argument("--host", type=host, default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 or :: for every interface)")
    s.add_argument("--port", type=port, default=50051, help="default 50051; 0 picks a free port")
    s.add_argument("--checkpoint", help="policy checkpoint, if it moved since the index was built")
    s.add_argument("--tls-cert", help="server certificate, PEM (serve over TLS; with --tls-key)")
    s.add_argument("--tls-key", help="the certificate's private key, PEM, unencrypted")
    s.add_argument("--tls-client-ca", help="require client certificates signed by this CA (mutual TLS)")
    s.add_argument("--tokens", help="file of 'station_name token' lines; calls need 'Bearer <token>'")
    s.add_argument("--insecure", action="store_true",
                   help="plaintext (no TLS; not with --tls-cert): local development; auth only if --tokens")
    s.add_argument("--fsync", action="store_true", help="fsync every micro-batch before acknowledging it "
                   "(durable against power loss, and on a network file system, which may report a failed write only at "
                   "fsync or close; default: against process crashes)")
    s.add_argument("--vectors", choices=("memory", "disk"), default="memory",
                   help="where each stored pair's projected gradient (k x 4 bytes) is kept for validation changes: "
                   "memory (fastest rescoring; the server's memory grows with the store), or disk (read back from "
                   "the store at each AddValidation/RemoveValidation, a few times slower; memory grows a few hundred "
                   "bytes a pair)")
    s.add_argument("--budget", type=nonneg_int, help="top-N budget for in_budget (default: half the stored trajectories, at least 1)")
    s.add_argument("--max-queue", type=positive_int, default=4096, help="queued pairs before RESOURCE_EXHAUSTED (one trajectory may hold at most the room left beside it)")
    s.add_argument("--max-batch", type=positive_int, default=256,
                   help="pairs per featurizer call at most (a quarter of it from one trajectory while other streams are about)")
    s.add_argument("--max-message-mb", type=positive_int, default=16,
                   help="largest request or reply (default: 16); a larger reply is refused naming a page size that fits")
    s.add_argument("--workers", type=positive_int, default=64, help="open streams at most (default: 64; one more is RESOURCE_EXHAUSTED); 8 more calls "
                   "of other kinds are served beside them")
    s.add_argument("--archive-root", action="append", default=[], metavar="DIR",
                   help="RerankArchive may read archives under DIR only (repeatable; none: RerankArchive is refused "
                        "with PERMISSION_DENIED; '..' paths are INVALID_ARGUMENT, symlinks out PERMISSION_DENIED)")
    s.add_argument("--rate-limit", type=nonneg_float, default=0.0, help="pairs/s per station (0 = unlimited); "
                   "over it: RESOURCE_EXHAUSTED. A station is its token's name (--tokens), else its client certificate's "
                   "subject, else its host: stations on one host without tokens or certificates share one limit")
    s.add_argument("--rate-burst", type=nonneg_float, default=0.0, help="token-bucket size (default max(64, rate))")
    s.add_argument("--max-pairs-per-call", type=nonneg_int, default=0, help="pairs per ScorePairs call (0 = unlimited)")
    s.add_argument("--featurizer-process", choices=("auto", "on", "off"), default="auto",
                   help="featurize stream pairs in a child process, off the server's GIL (auto: with 2+ CPUs)")
    s.add_argument("--featurizer-threads", type=positive_int, help="torch threads of that child (default 1)")
    s.add_argument("--stats-every", type=nonneg_float, default=600.0, metavar="SECONDS",
                   help="a line on stderr every SECONDS with the pairs stored since the last (pairs/s, batches), the "
                   "queue, streams open and the store's free disk; none while nothing was stored (0: never)")
    s.add_argument("--stop-on-stdin-eof", action="store_true",
                   help="also stop (cleanly, as on SIGTERM) when stdin closes: for a supervisor that starts qoq serve "
                   "with a pipe as its stdin, so the server ends with it however it dies (qoq demo does)")
    s.add_argument("--aio", action=argparse.BooleanOptionalAction, default=None,
                   help="grpc.aio server, one event-loop thread for every stream (the default); --no-aio: grpc's "
                   "thread pool, a pool thread and a reader thread per stream (also the default when "
                   "$QOQ_SERVE_AIO=0)")
    s.set_defaults(func=cmd_serve)

    st = sub.add_parser("stream", help="replay an archive's demos to a server as teleop stations would")
    connection.client_args(st)
    st.add_argument("--archive", required=True, help="zarr store or robomimic .hdf5")
    st.add_argument("--obs-keys", type=obs_keys,
                    help="observation keys, comma-separated, concatenated in order (default: those the server's index "
                         "records, else all low-dim / data/obs; other keys, or another order, are refused)")
    st.add_argument("--hz", type=nonneg_float, default=20.0, help="sensor rate per station (0 = flat out)")
    st.add_argument("--stations", type=positive_int, default=8, help="simulated teleop stations streaming at once")
    st.add_argument("--window", type=positive_int, default=1, help="pairs in flight per station (1: each send waits for "
                    "its score, as at a teleop station; more: a replay pipelines, the server forms bigger batches; "
                    "at most half the server's --max-queue: a larger one is lowered to it)")
    st.add_argument("--filter-key", help="robomimic hdf5: stream only the demos of split mask/KEY (LeRobot: qoq "
                    "import --filter-key first)")
    st.add_argument("--ignore-context", action="store_true",
                    help="stream demos cut from longer recordings (a store's data/context) without their earlier "
                         "observations (by default step 0 carries them): with a policy of history > 1 their first "
                         "windows then differ from qoq rank's")
    st.add_argument("--prefix", default="", help="prepended to trajectory ids (to replay an archive twice)")
    st.add_argument("--station-name", default="replay", help="what the simulated stations call themselves: station K "
                    "sends NAME-K (qoq-station metadata, recorded beside what the server knows the caller as: qoq top "
                    "--by-station)")
    st.add_argument("--limit", type=positive_int, help="replay only the first N demos")
    st.add_argument("--quiet", action="store_true", help="only the final summary")
    st.set_defaults(func=cmd_stream)


SERVE_LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class _Stats:
    """``qoq serve --stats-every``: a periodic line of what was stored (the log said nothing of normal work: 0
    bytes per 1,000 pairs in the operations walkthrough)."""

    def __init__(self, scorer, running, every: float) -> None:
        self.scorer, self.running, self.every = scorer, running, every
        self.at, self.pairs, self.batches = time.monotonic(), scorer.n_batched_pairs, scorer.n_batches

    def maybe_say(self) -> None:
        now = time.monotonic()
        if not self.every or now - self.at < self.every:
            return
        s = self.scorer
        pairs, batches = s.n_batched_pairs - self.pairs, s.n_batches - self.batches
        took = now - self.at
        self.at, self.pairs, self.batches = now, s.n_batched_pairs, s.n_batches
        if not pairs:
            return
        from qoq.server.storedir import free_bytes

        room = free_bytes(s.store.dir)
        free = f"{room / 2**30:.1f} GiB free" if room else "free disk unknown"
        print(f"{time.strftime('%Y-%m-%d %H:%M:%S')} stats: {pairs} pairs scored in {took:.0f} s ({pairs / took:.1f}/s, "
              f"{batches} micro-batches), {s.pairs.n} stored in all, queue {s.queued}/{s.max_queue}, "
              f"{self.running.open_streams()} streams open, store {free}"
              + (f", OUT OF SERVICE: {s.pairs.broken}" if s.pairs.broken else ""), file=sys.stderr, flush=True)


def cmd_serve(a: argparse.Namespace) -> int:
    import logging

    from qoq.server.app import ServerConfig, check_security, open_scorer, start

    # warnings and worse on stderr, timestamped (they went through Python's last-resort handler: no time, no level)
    logging.basicConfig(level=logging.WARNING, format=SERVE_LOG_FORMAT, stream=sys.stderr)
    from qoq.server.pages import keep_freed_memory

    sys.setswitchinterval(0.0005)  # many stream threads: hand the GIL over quickly (latency)
    keep_freed_memory()  # per-batch buffers reuse the process's pages (see server/pages.py)

    from qoq.indexer.errors import InvalidInput

    child = a.featurizer_process == "on" or (a.featurizer_process == "auto" and (os.cpu_count() or 1) >= 2)
    if a.featurizer_threads is not None and not child:  # (ignored without a word)
        why = "--featurizer-process off" if a.featurizer_process == "off" else \
            "this 1-CPU machine, where --featurizer-process auto starts none (pass --featurizer-process on)"
        raise InvalidInput(f"--featurizer-threads sets the featurizer child's threads: there is no child with {why}")
    if a.rate_burst and not a.rate_limit:
        raise InvalidInput("--rate-burst sizes the --rate-limit token bucket: it needs --rate-limit")
    cfg = ServerConfig(host=a.host, port=a.port, tls_cert=a.tls_cert, tls_key=a.tls_key,
                       tls_client_ca=a.tls_client_ca, tokens=a.tokens, insecure=a.insecure,
                       max_message_bytes=a.max_message_mb * 1024 * 1024, max_workers=a.workers,
                       max_queue=a.max_queue, max_batch=a.max_batch, budget=a.budget,
                       archive_roots=tuple(a.archive_root), max_pairs_per_call=a.max_pairs_per_call,
                       rate_limit=a.rate_limit, rate_burst=a.rate_burst,
                       featurizer_process=child,
                       featurizer_threads=a.featurizer_threads or 1, fsync=a.fsync,
                       vectors=a.vectors)
    if a.aio is not None:
        cfg = dataclasses.replace(cfg, aio=a.aio)
    check_security(cfg)
    if a.tls_cert:
        from qoq.proto.tlsfiles import not_after

        left = (not_after(a.tls_cert) or float("inf")) - time.time()
        if left < 14 * 86400:  # (an expired one is refused; this one soon fails every station's handshake)
            print(f"note: --tls-cert {a.tls_cert} expires in {left / 86400:.1f} days", file=sys.stderr)
    created = not os.path.exists(a.store)
    import contextlib

    done = threading.Event()
    if a.stop_on_stdin_eof:  # (from the start: a supervisor killed while the index loads)
        try:
            stdin = sys.stdin.fileno()
            os.fstat(stdin)
        except (AttributeError, ValueError, OSError):  # (fd 0 closed: the watcher died, the server ran on)
            raise InvalidInput("--stop-on-stdin-eof: this process has no stdin to watch (fd 0 is closed)") from None

        def watch_stdin() -> None:
            try:  # (os.read, not sys.stdin: a daemon thread inside a buffered read aborted the exit, SIGABRT)
                while os.read(stdin, 4096):
                    pass
            except (OSError, ValueError):
                pass
            print("stdin closed (--stop-on-stdin-eof): stopping", file=sys.stderr, flush=True)
            done.set()

        threading.Thread(target=watch_stdin, name="qoq-stdin-eof", daemon=True).start()
    _say_what_opens(a.store, a.vectors == "memory")
    with contextlib.redirect_stdout(sys.stderr):  # (a policy factory that prints came before "listening on")
        scorer = open_scorer(a.index, a.store, cfg, a.checkpoint)
    say_discarded(scorer, a.store)
    try:
        running = start(scorer, cfg)
    except BaseException:
        scorer.close()  # (its featurizer child too: no stray traceback from it after the error)
        if created:  # (a failed bind left the new, empty store behind)
            import shutil

            shutil.rmtree(a.store, ignore_errors=True)
        raise
    # the handlers before the first line: a SIGTERM right after it ended the server without a clean stop
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    if hasattr(signal, "SIGUSR1"):  # micro-batch statistics since the last report, on stderr
        last = {"n": 0, "pairs": 0, "sizes": {}}

        def report(*_):
            sizes = {b: n - last["sizes"].get(b, 0) for b, n in list(scorer.batch_sizes.items())}
            sizes = {b: n for b, n in sizes.items() if n}
            nb, npairs = scorer.n_batches - last["n"], scorer.n_batched_pairs - last["pairs"]
            last.update(n=scorer.n_batches, pairs=scorer.n_batched_pairs, sizes=dict(scorer.batch_sizes))
            print("batch-stats " + json.dumps({"batches": nb, "pairs": npairs, "sizes": sizes}), file=sys.stderr,
                  flush=True)
        signal.signal(signal.SIGUSR1, report)
    if hasattr(signal, "SIGHUP"):  # revoke/add tokens without a restart (the file's mtime is watched too)
        signal.signal(signal.SIGHUP, lambda *_: threading.Thread(target=running.reload_tokens, daemon=True).start())
    print(f"listening on {a.host}:{running.port}", flush=True)
    info = scorer.info()
    print(f"config {info['config_hash']} policy {info['policy']} dim {info['dim']}: {info['n_stored_pairs']} stored pairs, "
          f"{info['n_trajectories']} trajectories, {info['n_positive_trajectories']}+/{info['n_negative_trajectories']}- "
          f"validation trajectories, search {info['index_search']}", file=sys.stderr, flush=True)
    stats = _Stats(scorer, running, a.stats_every)
    while not done.wait(0.5):  # (a timed wait: a signal the kernel hands to another of the server's threads runs
        stats.maybe_say()      #  its handler only when the main thread wakes; untimed, a SIGTERM was never seen)
    running.stop(grace=2.0)
    if scorer.n_batches:
        sizes = " ".join(f"{b}:{n}" for b, n in sorted(scorer.batch_sizes.items()))
        print(f"micro-batches: {scorer.n_batches}, {scorer.n_batched_pairs} pairs (mean "
              f"{scorer.n_batched_pairs / scorer.n_batches:.2f}); sizes {sizes}", file=sys.stderr, flush=True)
    return 0


def _say_what_opens(store: str, into_memory: bool = True) -> None:
    """One stderr line before a big store loads (its vectors read into memory: a minute or more, and nothing was
    said until "listening on"). A hint read from its state.json; the store itself is checked as it opens."""
    try:
        with open(os.path.join(store, "state.json"), "rb") as f:
            n, dim = (lambda d: (int(d.get("n_pairs", 0)), int(d.get("dim", 0))))(json.load(f))
    except (OSError, ValueError, TypeError, AttributeError):
        return
    if n * dim * 4 >= 256 << 20:
        print(f"opening the store {store}: {n:,} stored pairs ({n * dim * 4 / 2**30:.1f} GB of vectors to read "
              + ("into memory)" if into_memory else "and check; --vectors disk leaves them there)"), file=sys.stderr,
              flush=True)


def say_discarded(scorer, store: str, min_share: float = 0.1, min_bytes: int = 64 << 20) -> None:
    """A stderr note at the start when discarded takes hold much of the store (their rows stay until a compaction)."""
    c = scorer.pairs.counts()
    n, gone = c["n_stored_pairs"], c["n_discarded_pairs"]
    size = gone * scorer.engine.featurizer.dim * 4
    if n and gone / n >= min_share and size >= min_bytes:
        print(f"note: {gone:,} of the store's {n:,} stored pairs ({gone / n:.0%}; {size / 2**20:,.0f} MB of vectors) "
              f"are discarded takes': `qoq store compact --store {store} --out NEW`, with the server stopped, copies "
              "the store without them", file=sys.stderr, flush=True)


def cmd_stream(a: argparse.Namespace) -> int:
    import numpy as np

    from qoq.client.archive import ObsKeysError, check_ids, contexts, read_demos
    from qoq.client.messages import most_in_flight
    from qoq.client.replay import replay
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.storage import obs_keys_for

    given = list(a.obs_keys) if a.obs_keys else None
    try:  # the archive is checked before any server is asked (a typo is not a 10 s wait)
        demos, unread = read_demos(a.archive, given, a.filter_key), None
    except ObsKeysError as e:  # (without --obs-keys it may need the index's keys: also an unused default key of
        if given:              #  strings or NaN is no fault of the archive's; any other error is said at once)
            raise
        demos, unread = None, e
    client = connection.connect(a, station=a.station_name)
    try:
        info = client.info()
        keys = obs_keys_for(given, list(info.obs_keys) or None, "the server's index", info.obs_keys_default or None,
                            a.archive)
        if keys != given or demos is None:
            if keys is None:
                raise unread
            demos = read_demos(a.archive, keys, a.filter_key)
        # demos cut from longer recordings send their earlier observations with step 0 (a policy with history
        # sees them in its first windows, as qoq rank does); a history-1 policy needs none
        cut = contexts(a.archive, keys, info.history - 1) if info.history > 1 and not a.ignore_context else {}
        if a.prefix:
            check_ids(a.archive, [a.prefix + d[0] for d in demos], "trajectory id (with --prefix)")
    except BaseException:
        client.close()
        raise
    demos = demos[: a.limit]
    most = most_in_flight(info)
    if most is not None and a.window > most:  # (more is refused as back-pressure, waited out)
        print(f"--window {a.window} is over half the server's queue (--max-queue {info.max_queue}), the most one "
              f"trajectory may hold: streaming with --window {most}", file=sys.stderr)
        a.window = most
    dims = {d[1].shape[1] for d in demos}, {d[2].shape[1] for d in demos}
    for what, want, got in (("obs", info.obs_dim, dims[0]), ("action", info.action_dim, dims[1])):
        if want and got != {want}:
            client.close()
            raise InvalidInput(f"{a.archive}: {what} dim {sorted(got)} but the server's index takes {want}")
    hushed = threading.Event()  # stdout went away (`qoq stream ... | head`): go on streaming, quietly

    def say(msg: str) -> None:
        if not (a.quiet or hushed.is_set()):
            try:
                print(msg, flush=True)
            except BrokenPipeError:
                hushed.set()

    every = max(1, int(a.hz or 20))

    def on_score(k: int, tid: str, r) -> None:
        if r.step % every == 0:
            say(f"station {k:2d} {tid} step {r.step:4d} score {r.score:+.4f} mean {r.running_mean:+.4f}")

    def on_finish(k: int, tid: str, f) -> None:
        tr = f.trajectory
        say(f"station {k:2d} {tid} finished: score {tr.score:+.4f} rank {tr.rank}/{f.n_trajectories} "
            f"{'IN' if tr.in_budget else 'out of'} budget {f.budget}")

    res = replay(client, [(a.prefix + tid, obs, act, *([cut[tid]] if tid in cut else [])) for tid, obs, act in demos],
                 a.stations, a.hz, a.window, on_score, on_finish)
    client.close()

    def tell(msg: str) -> None:  # the summary, even with --quiet; the errors below must follow a closed stdout
        if not hushed.is_set():
            try:
                print(msg, flush=True)
            except BrokenPipeError:
                hushed.set()

    lat, dup = res.latencies, res.duplicates
    if lat:
        ms = np.asarray(lat) * 1e3
        # with more than one pair in flight a score is read only when the window fills, so the time from
        # send to read is not the score's latency: it is reported with --window 1 alone
        late = (f"latency p50 {np.percentile(ms, 50):.1f} ms p99 {np.percentile(ms, 99):.1f} ms" if a.window == 1
                else "latency measured with --window 1 only")
        tell(f"{len(ms)} pairs from {res.finished} of {len(demos)} demos in {res.wall_s:.1f}s "
             f"({len(ms) / res.wall_s:.0f} pairs/s); {late}")
    if dup and dup == len(lat):
        tell(f"all {len(lat)} pairs were already stored (a replay of stored demos: scores as stored, nothing new; "
             "--prefix replays them as new trajectories)")
    elif dup:
        tell(f"{dup} of those pairs were already stored (sent before, e.g. by a run that stopped: "
             f"their stored scores came back) and {len(lat) - dup} were new")
    for e in res.errors:  # (`| head` hid them, and exited 1: the summary's print raised BrokenPipeError first)
        print(f"qoq stream: error: {e}", file=sys.stderr)
    if any("with another obs/action" in e for e in res.errors):
        print("qoq stream: those demos' ids are stored with other pairs (another archive streamed before?): "
              "--prefix P streams them under new ids", file=sys.stderr)
    if res.not_streamed:
        print(f"qoq stream: {res.not_streamed} demos not started", file=sys.stderr)
    if any(": server answered UNAVAILABLE" in e for e in res.errors):  # (a restart: said what to do next)
        print("qoq stream: the server went away (a restart is waited on up to 60 s without progress); once it is "
              "back, the same command goes on where each demo stopped (pairs it had stored are answered from the "
              "store, not stored twice)", file=sys.stderr)
    if hushed.is_set():  # (what the closed pipe did not take would fail the exit's flush)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 2 if res.errors else 0
