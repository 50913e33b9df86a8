"""Fixtures of the serving tests: a tiny archive, a 50-step mlp policy, a k=256 index, and servers
(in-process for speed, or a ``python -m qoq.cli serve`` subprocess)."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest

from qoq.indexer.trajectory import Trajectory

OBS_DIM, ACT_DIM = 5, 2


def rpc_code(fn, *a, **kw) -> grpc.StatusCode:
    """The status code of the RpcError that calling ``fn`` (and draining a returned stream) raises."""
    with pytest.raises(grpc.RpcError) as e:
        r = fn(*a, **kw)
        if hasattr(r, "__iter__") and not isinstance(r, (list, tuple)):
            list(r)
    return e.value.code()


class PipeLines:
    """The lines a subprocess writes to a pipe, read by a thread: ``wait_for`` waits for a condition on them
    (a fixed sleep before looking failed on a starved machine: the process had printed nothing yet)."""

    def __init__(self, pipe) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self._thread.start()

    def _read(self, pipe) -> None:
        for line in pipe:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self.lines.append("")  # (end of the pipe)
            self._cond.notify_all()

    def wait_for(self, text: str, count: int = 1, timeout: float = 60.0) -> bool:
        """Whether ``count`` lines containing ``text`` came within ``timeout`` s (False at the pipe's end)."""
        def seen() -> bool:
            return sum(text in ln for ln in self.lines) >= count or (bool(self.lines) and self.lines[-1] == "")
        with self._cond:
            self._cond.wait_for(seen, timeout)
            return sum(text in ln for ln in self.lines) >= count

    def text(self, timeout: float = 30.0) -> str:
        """Everything, once the pipe has ended (the process is gone)."""
        self._thread.join(timeout)
        with self._cond:
            return "".join(self.lines)


def synth(n: int, good: bool | None = None, t: int = 16, seed: int = 0, prefix: str = "demo") -> list[Trajectory]:
    rng = np.random.default_rng(seed)
    w = np.linspace(-1, 1, OBS_DIM * ACT_DIM).reshape(OBS_DIM, ACT_DIM)
    out = []
    for i in range(n):
        g = (i % 2 == 0) if good is None else good
        o = rng.normal(size=(t + i % 3, OBS_DIM))
        a = (o @ w) * (1 if g else -1) + 0.05 * rng.normal(size=(len(o), ACT_DIM))
        out.append(Trajectory(f"{prefix}_{i}", o, a, g))
    return out


@dataclass
class Artefacts:
    root: Path
    archive: Path
    checkpoint: Path
    index: Path
    trajectories: list[Trajectory]
    validation: list[Trajectory]
    negative: list[Trajectory]


def build_artefacts(root: Path, history: int = 1) -> Artefacts:
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine
    from qoq.indexer.policies import build, save_checkpoint
    from qoq.indexer.storage import write_zarr
    from qoq.indexer.train import TrainConfig, train_policy

    root.mkdir(parents=True, exist_ok=True)
    trajs = synth(8)
    val, neg = synth(3, True, seed=1, prefix="val"), synth(2, False, seed=2, prefix="neg")
    policy = build("mlp", obs_dim=OBS_DIM, action_dim=ACT_DIM, history=history, hidden=32)
    train_policy(policy, trajs, TrainConfig(steps=50, batch_size=64), progress=False)
    ckpt = save_checkpoint(policy, root / "policy.pt")
    eng = Engine.create("mlp", ckpt, projector=ProjectorConfig(proj_dim=256))
    eng.add_validation(val[:2], "positive")
    eng.save(root / "index")
    write_zarr(root / "archive.zarr", trajs)
    return Artefacts(root, root / "archive.zarr", ckpt, root / "index", trajs, val, neg)


@pytest.fixture(scope="session")
def artefacts(tmp_path_factory) -> Artefacts:
    return build_artefacts(tmp_path_factory.mktemp("qoq_serve"))


@pytest.fixture(scope="session")
def artefacts_h3(tmp_path_factory) -> Artefacts:
    return build_artefacts(tmp_path_factory.mktemp("qoq_serve_h3"), history=3)


def pki(tmp_path: Path) -> dict:
    """A CA, a server cert (localhost) and a client cert signed by it, plus a rogue self-signed client."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.timezone.utc)

    def make(cn, issuer=None, issuer_key=None, ca=False, san=None):
        key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
        b = (x509.CertificateBuilder().subject_name(name).issuer_name(issuer or name).public_key(key.public_key())
             .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
             .not_valid_after(now + datetime.timedelta(days=1))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if san:
            b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName(san)]), critical=False)
        cert = b.sign(issuer_key or key, hashes.SHA256())
        cp, kp = tmp_path / f"{cn}.pem", tmp_path / f"{cn}.key"
        cp.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        kp.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()))
        return cert, key, cp, kp

    ca, ca_key, ca_pem, _ = make("qoq-ca", ca=True)
    _, _, srv_pem, srv_key = make("server", ca.subject, ca_key, san="localhost")
    _, _, cli_pem, cli_key = make("station-7", ca.subject, ca_key)
    _, _, rogue_pem, rogue_key = make("rogue")
    return {"ca": ca_pem, "server": (srv_pem, srv_key), "client": (cli_pem, cli_key), "rogue": (rogue_pem, rogue_key)}


class InProcess:
    """A server in this process on an ephemeral port, and a client to it."""

    def __init__(self, index: Path, store: Path, **cfg) -> None:
        from qoq.client import connect
        from qoq.indexer.engine import Engine
        from qoq.server.app import ServerConfig, start
        from qoq.server.core import LiveScorer

        token = cfg.pop("client_token", None)
        client_kw = cfg.pop("client_kw", {})
        self.cfg = ServerConfig(insecure=cfg.pop("insecure", True), **cfg)
        self.scorer = LiveScorer(Engine.load(index), str(store), self.cfg.max_queue, self.cfg.max_batch, self.cfg.budget,
                                 self.cfg.archive_roots, vectors=self.cfg.vectors)
        try:
            self.running = start(self.scorer, self.cfg)
        except BaseException:
            self.scorer.close()  # (the store stays locked otherwise)
            raise
        self.addr = f"127.0.0.1:{self.running.port}"
        self.client = connect(self.addr, token, **client_kw)

    def close(self) -> None:
        self.client.close()
        self.running.stop(grace=0.5)


@pytest.fixture(params=[False, True], ids=["sync", "aio"])
def server(request, artefacts, tmp_path):
    """Every test on this fixture runs against both servers (grpc's thread pool, ``--no-aio``, and
    grpc.aio, the default)."""
    s = InProcess(artefacts.index, tmp_path / "store", archive_roots=(str(artefacts.root),), aio=request.param)
    yield s
    s.close()


class ReservedPort:
    """A loopback port nothing listens on, held (bound, not listening) until :meth:`release` or the ``with``
    block's end, so no other socket -- another test's connection given it as its source port -- takes it
    meanwhile: a port picked and closed at once stayed free for the seconds until the test's server bound it
    only by luck. A connection to it is refused, as to a server not up yet. Release it right before the
    server binds (qoq's servers turn SO_REUSEPORT off: a second one must not share a port unseen)."""

    def __init__(self) -> None:
        self._sk: socket.socket | None = socket.socket()
        self._sk.bind(("127.0.0.1", 0))
        self.port: int = self._sk.getsockname()[1]

    def release(self) -> None:
        if self._sk is not None:
            self._sk.close()
            self._sk = None

    def __enter__(self) -> int:
        return self.port

    def __exit__(self, *_exc: object) -> None:
        self.release()


def start_subprocess(index: Path, store: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    """``python -m qoq.cli serve ... --port 0``; returns the process and the address it printed."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "serve", "--index", str(index), "--store", str(store),
                          "--port", "0", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    from qoq.client.launch import NotListening, wait_listening

    try:
        return p, wait_listening(p, 120.0)
    except NotListening as e:
        p.kill()
        raise RuntimeError(f"{e} {p.stderr.read()}") from None


def train_index_rank(tmp_path: Path, archive: Path, obs_keys: str, steps: int = 20,
                     proj_dim: int = 64) -> tuple[Path, dict[str, float]]:
    """A tiny mlp trained on ``archive`` with ``--obs-keys``, an index of it, and ``qoq rank``'s scores of it
    (the offline reference a server's must equal): ``(index dir, trajectory id -> score)``."""
    import csv

    from qoq.cli.main import main

    ck, ix = str(tmp_path / "p.pt"), tmp_path / "ix"
    assert main(["train", "--archive", str(archive), "--policy", "mlp", "--out", ck, "--steps", str(steps),
                 "--width", "16", "--obs-keys", obs_keys]) == 0
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", ck, "--validation", str(archive), "--out",
                 str(ix), "--proj-dim", str(proj_dim)]) == 0
    assert main(["rank", "--index", str(ix), "--archive", str(archive), "--out", str(tmp_path / "r.csv")]) == 0
    with open(tmp_path / "r.csv") as f:
        return ix, {r["trajectory_id"]: float(r["score"]) for r in csv.DictReader(f)}
