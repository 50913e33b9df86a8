"""Assemble the gRPC server: servicer, auth, TLS, health checking, reflection, message limits."""
from __future__ import annotations

import os
from concurrent import futures
from dataclasses import dataclass, field
from pathlib import Path

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput
from qoq.proto.qoq.v1 import qoq_pb2 as pb
from qoq.proto.tlsfiles import certificates_problem, key_pair_problem

from .auth import TokenAuth, load_tokens, server_credentials
from .core import LiveScorer
from .handlers import add_scoring_service
from .limits import Limits, StationLimiter
from .options import bind_error, max_rpcs, server_options
from .service import ScoringServicer
from .storedir import lock_store, refuse_foreign, refuse_inside

SERVICE = pb.DESCRIPTOR.services_by_name["Scoring"].full_name
MAX_MESSAGE_BYTES = 16 * 1024 * 1024


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 0
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_client_ca: str | None = None
    tokens: str | None = None
    insecure: bool = False
    max_message_bytes: int = MAX_MESSAGE_BYTES
    max_workers: int = 64
    max_queue: int = 4096
    max_batch: int = 256
    budget: int | None = None
    archive_roots: tuple[str, ...] = ()   # RerankArchive reads only under these (none: refused)
    max_pairs_per_call: int = 0           # per ScorePairs call (0 = unlimited)
    rate_limit: float = 0.0               # pairs/s per station (0 = unlimited)
    rate_burst: float = 0.0
    tokens_check_every: float = 1.0       # seconds between tokens-file mtime checks
    featurizer_process: bool = False      # featurize stream pairs in a child process (server/featproc.py)
    featurizer_threads: int = 1           # torch intra-op threads of that child
    fsync: bool = False                   # fsync each log record before acknowledging (power-loss durable)
    vectors: str = "memory"               # stored vectors in memory, or read from the store (disk)
    # grpc.aio (one event-loop thread for every stream) or grpc's thread pool (a pool thread plus a
    # reader thread per stream). 16 asyncio stations flat out here: aio served 1.32-1.40x the pairs/s of
    # the thread pool with one pair in flight each, 1.28-1.72x with four; at 20 Hz p99 0.83-0.89x
    # (README; benchmarks/results/serve.json and serve_transformer.json; earlier runs 1.21-1.40x,
    # 1.07-1.59x, 0.87-0.98x; the transformer's slower serve_transformer_first_run.json 1.05x, 0.85x, 1.01x)
    aio: bool = field(default_factory=lambda: os.environ.get("QOQ_SERVE_AIO", "1").strip().lower()
                      not in ("0", "false", "no", "off"))


@dataclass
class Running:
    server: grpc.Server
    scorer: LiveScorer
    port: int
    health: health.HealthServicer
    auth: TokenAuth | None = None
    servicer: ScoringServicer | None = None

    def open_streams(self) -> int:
        return self.servicer.open_streams if self.servicer else 0

    def reload_tokens(self) -> bool:
        """Re-read the tokens file (``qoq serve`` does it on SIGHUP)."""
        return self.auth.reload() if self.auth else False

    def stop(self, grace: float | None = 1.0) -> None:
        self.health.enter_graceful_shutdown()
        self.server.stop(grace).wait()
        self.scorer.close()


def check_security(cfg: ServerConfig) -> None:
    tls = cfg.tls_cert or cfg.tls_key
    if tls and not (cfg.tls_cert and cfg.tls_key):
        raise InvalidInput("--tls-cert and --tls-key go together")
    if cfg.insecure and tls:  # (it served TLS that checked no client at all, without a word)
        raise InvalidInput("--insecure means plaintext: it does not go with --tls-cert/--tls-key; a TLS server "
                           "takes --tokens and/or --tls-client-ca to check its clients")
    if not cfg.insecure:
        if not tls:
            raise InvalidInput("serving needs TLS (--tls-cert/--tls-key) and --tokens or --tls-client-ca; "
                               "pass --insecure for plaintext without auth (localhost development only)")
        if not (cfg.tokens or cfg.tls_client_ca):
            raise InvalidInput("TLS without client authentication: pass --tokens FILE and/or --tls-client-ca")
    if cfg.tls_client_ca and not tls:
        raise InvalidInput("--tls-client-ca needs --tls-cert/--tls-key")
    for path in (cfg.tls_cert, cfg.tls_key, cfg.tls_client_ca):
        if path and not Path(path).is_file():
            raise InvalidInput(f"{path}: no such TLS file")
    bad = key_pair_problem(cfg.tls_cert, cfg.tls_key, "--tls-cert", "--tls-key") if cfg.tls_cert else None
    bad = bad or (certificates_problem(cfg.tls_client_ca, "--tls-client-ca") if cfg.tls_client_ca else None)
    if bad:  # (grpc's own refusal came after the index loaded, as "cannot bind ...: the port is in use")
        raise InvalidInput(bad)
    if cfg.tokens:
        load_tokens(cfg.tokens)  # a bad file fails here, before the store is opened and the featurizer started


def start(scorer: LiveScorer, cfg: ServerConfig) -> Running:
    """Start serving ``scorer``; returns once the server accepts calls (port resolved)."""
    check_security(cfg)
    auth = TokenAuth.from_file(cfg.tokens, cfg.tokens_check_every) if cfg.tokens else None
    if cfg.aio:
        from .aio import AioRunning

        creds = server_credentials(cfg.tls_cert, cfg.tls_key, cfg.tls_client_ca) if cfg.tls_cert else None
        limiter = StationLimiter(Limits(cfg.max_pairs_per_call, cfg.rate_limit, cfg.rate_burst), auth)
        return AioRunning(scorer, cfg, creds, limiter, auth, SERVICE)
    interceptors = [auth] if auth else []
    options = server_options(cfg)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_rpcs(cfg), thread_name_prefix="qoq-rpc"),
                         interceptors=interceptors, options=options, maximum_concurrent_rpcs=max_rpcs(cfg))
    limiter = StationLimiter(Limits(cfg.max_pairs_per_call, cfg.rate_limit, cfg.rate_burst), auth)
    servicer = ScoringServicer(scorer, limiter, auth, cfg.max_message_bytes, cfg.max_workers)
    add_scoring_service(servicer, server)
    hs = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(hs, server)
    reflection.enable_server_reflection((SERVICE, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    addr = f"{cfg.host}:{cfg.port}"
    try:
        if cfg.tls_cert:
            port = server.add_secure_port(addr, server_credentials(cfg.tls_cert, cfg.tls_key, cfg.tls_client_ca))
        else:
            port = server.add_insecure_port(addr)
    except RuntimeError as e:  # grpcio raises where older versions returned port 0
        raise bind_error(addr, e, bool(cfg.tls_cert)) from None
    if port == 0:
        raise bind_error(addr, RuntimeError("port 0"), bool(cfg.tls_cert))
    server.start()

    def not_serving(_why: str = "") -> None:
        for name in ("", SERVICE):
            hs.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    scorer.pairs.on_out_of_service.append(not_serving)  # (first: out of service from now on is told)
    for name in ("", SERVICE):
        hs.set(name, health_pb2.HealthCheckResponse.SERVING)
    if scorer.pairs.broken is not None:  # (it went out before the hook: while the store opened, say)
        not_serving()
    return Running(server, scorer, port, hs, auth, servicer)


def open_scorer(index_dir: str | Path, store_dir: str | Path, cfg: ServerConfig, checkpoint: str | None = None,
                batch_size: int = 256) -> LiveScorer:
    store = Path(store_dir)
    refuse_inside(store, Path(index_dir), Path(index_dir))  # (before the index loads: these refusals came after
    refuse_foreign(store)                                   #  seconds of it; the checkpoint folder's check follows)
    if (store / "lock").exists():
        os.close(lock_store(store))  # (a probe: PairStore takes the lock for good)
    engine = Engine.load(index_dir, batch_size=batch_size, checkpoint=checkpoint)
    refuse_inside(Path(store_dir), Path(index_dir), Path(engine.checkpoint))
    feat = None
    if cfg.featurizer_process:
        from .featproc import FeaturizerProcess

        feat = FeaturizerProcess(index_dir, engine.config_hash, engine.featurizer.dim, engine.checkpoint,
                                 cfg.featurizer_threads, batch_size)
    try:
        engine.warm_up()  # the in-process featurizer answers until the child is ready (and if it fails)
        return LiveScorer(engine, str(store_dir), max_queue=cfg.max_queue, max_batch=cfg.max_batch, budget=cfg.budget,
                          archive_roots=cfg.archive_roots, featurizer=feat, fsync=cfg.fsync,
                          vectors=cfg.vectors)
    except BaseException:
        if feat is not None:
            feat.close()
        raise
