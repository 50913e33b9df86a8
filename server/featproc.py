"""The live featurizer in a child process, so per-pair gradients do not contend for the server's GIL.

The server process decodes, queues, scores and stores; the child (``python -m qoq.server.featproc
INDEX [CHECKPOINT]``, torch with ``threads`` intra-op threads) loads the same featurizer and
answers ``featurize_windows`` requests over its stdin/stdout pipes (length-prefixed frames of raw
float32 bytes). While the child is starting, has failed, or returns an error, the caller
featurizes in process (:meth:`FeaturizerProcess.featurize_windows` returns None): nothing waits on
the child, and the results are the same numbers either way (same code and weights).

The child exits when its stdin closes, i.e. when the server exits or is killed (kill -9 included).
"""
from __future__ import annotations

import json
import logging
import os
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from .fdio import read_exact, write_all

log = logging.getLogger(__name__)
_REQ = struct.Struct("<IIII")     # batch, history, obs dim, action dim
_LEN = struct.Struct("<Q")


def _send(fd: int, payload: bytes) -> None:
    write_all(fd, _LEN.pack(len(payload)) + payload)


def _recv(fd: int) -> bytes | None:
    head = read_exact(fd, _LEN.size)
    if head is None:
        return None
    return read_exact(fd, _LEN.unpack(head)[0])


class FeaturizerProcess:
    """A child process featurizing stream windows; see the module docstring."""

    def __init__(self, index_dir: str | os.PathLike, expect_hash: str, dim: int, checkpoint: str | None = None,
                 threads: int = 1, batch_size: int = 256) -> None:
        self.expect_hash, self.dim = expect_hash, dim
        self._ready = threading.Event()
        self._failed = False
        self._lock = threading.Lock()
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "QOQ_FEATPROC_THREADS": str(threads)}
        cmd = [sys.executable, "-m", "qoq.server.featproc", str(Path(index_dir)), checkpoint or "", str(batch_size)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, bufsize=0)
        self._w, self._r = self.proc.stdin.fileno(), self.proc.stdout.fileno()
        threading.Thread(target=self._hello, name="qoq-featproc-start", daemon=True).start()

    def _hello(self) -> None:
        try:
            msg = _recv(self._r)
            info = json.loads(msg) if msg else {}
            if info.get("config_hash") != self.expect_hash or info.get("dim") != self.dim:
                raise RuntimeError(f"featurizer process reports {info or 'nothing'}")
            self._ready.set()
        except Exception as e:  # noqa: BLE001 -- fall back to featurizing in process
            if not self._failed:  # (closed before it was ready: nothing to report)
                log.warning("featurizer process unavailable (%s): featurizing in process", e)
            self._fail()

    def _fail(self) -> None:
        self._failed = True
        self.close()

    @property
    def ready(self) -> bool:
        return self._ready.is_set() and not self._failed

    def featurize_windows(self, windows: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """Vectors ``[b, dim]`` (float32), or None when the child cannot answer (use the engine)."""
        if not self.ready:
            return None
        w = np.ascontiguousarray(windows, np.float32)
        a = np.ascontiguousarray(actions, np.float32)
        b, h, d = w.shape
        with self._lock:
            try:
                _send(self._w, b"".join((_REQ.pack(b, h, d, a.shape[1]), w.tobytes(), a.tobytes())))
                out = _recv(self._r)
            except OSError as e:
                out = None
                log.warning("featurizer process failed (%s): featurizing in process", e)
            if out is None:
                self._fail()
                return None
        if out[:1] != b"\0":
            log.warning("featurizer process error: %s", out[1:].decode(errors="replace"))
            return None
        return np.frombuffer(out, np.float32, offset=1).reshape(b, self.dim).copy()

    def close(self) -> None:
        self._failed = True
        for f in (self.proc.stdin, self.proc.stdout):
            try:
                f.close()
            except OSError:
                pass
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def main(argv: list[str]) -> int:
    import signal

    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the server's to handle

    from qoq.indexer.engine import Engine

    from .pages import keep_freed_memory

    keep_freed_memory()  # as the server does: each call's tensors reuse this process's pages
    torch.set_num_threads(max(1, int(os.environ.get("QOQ_FEATPROC_THREADS", "1"))))
    index, checkpoint, batch = argv[0], argv[1] or None, int(argv[2]) if len(argv) > 2 else 256
    r, w = sys.stdin.fileno(), sys.stdout.fileno()
    sys.stdout = sys.stderr  # nothing else may write to the frame pipe
    eng = Engine.load(index, batch_size=batch, checkpoint=checkpoint, verify=False)  # (the server checked it)
    eng.warm_up()  # before announcing itself: until then the server featurizes in process
    try:
        _serve(eng, r, w)
    except BrokenPipeError:  # the server closed the pipes first (it exited, or failed to start)
        pass
    return 0


def _serve(eng, r: int, w: int) -> None:
    _send(w, json.dumps({"config_hash": eng.config_hash, "dim": eng.featurizer.dim}).encode())
    while True:
        msg = _recv(r)
        if msg is None:
            return
        try:
            b, h, d, a = _REQ.unpack_from(msg)
            wins = np.frombuffer(msg, np.float32, b * h * d, _REQ.size).reshape(b, h, d).copy()
            acts = np.frombuffer(msg, np.float32, b * a, _REQ.size + 4 * b * h * d).reshape(b, a).copy()
            vecs = np.ascontiguousarray(eng.featurize_windows(wins, acts), np.float32)
            _send(w, b"\0" + vecs.tobytes())
        except Exception as e:  # noqa: BLE001 -- reported to the server, which featurizes itself
            _send(w, b"\1" + f"{type(e).__name__}: {e}".encode())


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
