"""Processes QoQ starts end with it, and its waits see a Ctrl-C or SIGTERM at once (found by a review of
every command's interruption): the demo's server after the demo is killed with SIGKILL, a rollout worker after
its parent is, and the waits of ``qoq top --watch``, ``connect`` and the demo's server start."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from server_fixtures import artefacts  # noqa: F401
from thread_signal import needs_tgkill, qoq_taking_sigint, signal_other_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc, mkfifo: Linux")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # (a zombie not yet reaped by its new parent counts as gone)
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _gone_within(pid: int, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return not _alive(pid)


@pytest.mark.parametrize("how", ["stdin closed", "SIGTERM"])
def test_qoq_serve_stops_cleanly_when_its_stdin_closes(artefacts, tmp_path, how):
    """And a SIGTERM still stops it cleanly: its stdin-watching thread, blocked in a buffered read of stdin at
    the exit, aborted the interpreter (exit -6, 'could not acquire lock for <stdin>')."""
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "serve", "--index", str(artefacts.index), "--store",
                          str(tmp_path / "s"), "--insecure", "--port", "0", "--stop-on-stdin-eof"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        from qoq.client.launch import wait_listening

        assert wait_listening(p, 120).startswith("127.0.0.1:")
        if how == "SIGTERM":
            p.send_signal(signal.SIGTERM)
        else:
            p.stdin.close()
        assert p.wait(30) == 0, p.stderr.read()[-2000:]
        err = p.stderr.read()
        assert ("stdin closed (--stop-on-stdin-eof): stopping" in err) == (how == "stdin closed")
        assert "Fatal Python error" not in err
    finally:
        if p.poll() is None:
            p.kill()


def test_the_demo_server_ends_when_the_demo_is_killed_with_sigkill(artefacts, tmp_path):
    """The server runs in its own session (no Ctrl-C of the terminal reaches it): after a SIGKILL (or the OOM
    killer) of `qoq demo` it ran on for good, ~800 MB with its featurizer child, and held the store."""
    code = ("import sys; from pathlib import Path; from qoq.eval.demo import start_server\n"
            f"proc, addr = start_server(Path({str(artefacts.index)!r}), Path({str(tmp_path / 's')!r}), "
            f"Path({str(tmp_path / 'log')!r}))\n"
            "print(proc.pid, flush=True)\nimport time; time.sleep(600)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    server = None
    try:
        server = int(p.stdout.readline())
        assert _alive(server)
        p.kill()
        p.wait(10)
        assert _gone_within(server, 30), "the demo's server outlived the demo"
    finally:
        p.kill()
        if server and _alive(server):
            os.killpg(server, signal.SIGKILL)


def test_the_demo_server_start_gives_up_at_its_timeout(artefacts, tmp_path):
    """readline() blocked: a server that never printed 'listening on' held start_server past its timeout
    (a FIFO as the index manifest: still waiting 15 s into a 3 s timeout)."""
    import shutil

    from qoq.eval.demo import StageError, start_server

    ix = tmp_path / "ix"
    shutil.copytree(artefacts.index, ix)
    (ix / "index.json").unlink()
    os.mkfifo(ix / "index.json")  # (the server's read of it blocks)
    t0 = time.monotonic()
    with pytest.raises(StageError, match="server did not start within 3 s"):
        start_server(ix, tmp_path / "s", tmp_path / "log", timeout=3.0)
    assert time.monotonic() - t0 < 20


def test_a_rollout_worker_exits_when_its_parent_is_killed(tmp_path):
    code = ("import os, time, multiprocessing as mp\n"
            "from concurrent.futures import ProcessPoolExecutor\n"
            "from qoq.eval.rollout import _exit_with_parent\n"
            "if __name__ == '__main__':\n"
            "    pool = ProcessPoolExecutor(1, mp_context=mp.get_context('spawn'), initializer=_exit_with_parent)\n"
            "    print(pool.submit(os.getpid).result(), flush=True)\n"
            "    time.sleep(600)\n")
    (tmp_path / "parent.py").write_text(code)
    p = subprocess.Popen([sys.executable, str(tmp_path / "parent.py")], stdout=subprocess.PIPE, text=True)
    worker = None
    try:
        worker = int(p.stdout.readline())
        p.kill()
        p.wait(10)
        assert _gone_within(worker, 10), "the worker outlived its parent"
    finally:
        p.kill()
        if worker and _alive(worker):
            os.kill(worker, signal.SIGKILL)


def _interrupted_within(argv: list[str], seconds: float, settle: float) -> float:
    p = subprocess.Popen(qoq_taking_sigint(*argv), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(settle)  # (into the wait)
        assert p.poll() is None, p.stderr.read()
        signal_other_thread(p.pid, signal.SIGINT)
        t0 = time.monotonic()
        assert p.wait(seconds + 30) == 130 and "interrupted" in p.stderr.read()
        return time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@needs_tgkill
def test_qoq_top_watch_sees_a_ctrl_c_handed_to_another_thread_at_once(artefacts, tmp_path):
    """Its sleep between refreshes was one time.sleep(--watch): 29 s of a --watch 30."""
    from server_fixtures import InProcess

    srv = InProcess(artefacts.index, tmp_path / "s")
    try:
        assert _interrupted_within(["top", "--server", srv.addr, "--watch", "30"], 3, settle=4.0) < 3
    finally:
        srv.close()


@needs_tgkill
def test_connect_sees_a_ctrl_c_handed_to_another_thread_while_it_waits_for_a_server(tmp_path):
    """channel_ready_future(...).result(timeout=10) was one wait: 9.2 s with nothing listening."""
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert _interrupted_within(["top", "--server", f"127.0.0.1:{port}"], 3, settle=2.5) < 3


def test_stop_on_stdin_eof_without_a_stdin_is_refused_before_a_store_is_made(artefacts, tmp_path):
    """fd 0 closed: the watching thread died with an AttributeError traceback and the server ran on."""
    code = ("import os, subprocess, sys; os.close(0); "
            f"sys.exit(subprocess.run([sys.executable, '-m', 'qoq.cli', 'serve', '--index', {str(artefacts.index)!r}, "
            f"'--store', {str(tmp_path / 's')!r}, '--insecure', '--stop-on-stdin-eof']).returncode)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no stdin to watch (fd 0 is closed)" in r.stderr, r.stderr[-2000:]
    assert not (tmp_path / "s").exists()


def _hdf5_archive(path: Path, demos: int, steps: int) -> Path:
    import h5py
    import numpy as np

    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        for i in range(demos):
            g = f.create_group(f"data/demo_{i}")
            g["obs/state"] = rng.normal(size=(steps, 5)).astype("float32")
            g["actions"] = rng.normal(size=(steps, 2)).astype("float32")
    return path


@pytest.mark.parametrize("command", ["train", "import", "stream", "top --watch"])
def test_sigterm_ends_every_command_as_ctrl_c_does(artefacts, tmp_path, command):
    """SIGTERM (a timeout, a CI cancel, systemd) ended train / index / rank / import / stream / top by the default
    action: exit 143, no word, no clean-up -- a half-written import's temp folder stayed until the next write,
    stations were cut mid-call. It now ends them as Ctrl-C does: their clean-up runs, one line, then exit 143
    (128 + SIGTERM, as the signal's default action gives: supervisors read it as "terminated")."""
    from server_fixtures import InProcess

    srv = None
    out = tmp_path / "out"
    if command == "train":
        argv = ["train", "--archive", str(artefacts.archive), "--out", str(out / "p.pt"), "--policy", "mlp",
                "--steps", "1000000"]
        out.mkdir()
    elif command == "import":
        argv = ["import", str(_hdf5_archive(tmp_path / "big.hdf5", 3000, 40)), str(out / "big.zarr")]
        out.mkdir()
    else:
        srv = InProcess(artefacts.index, tmp_path / "s")
        argv = (["stream", "--server", srv.addr, "--archive", str(artefacts.archive), "--hz", "2", "--stations", "2"]
                if command == "stream" else ["top", "--server", srv.addr, "--watch", "30"])
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         text=True, env=env)
    chunks: list[str] = []
    reader = threading.Thread(target=lambda: chunks.extend(iter(lambda: p.stderr.read(1), "")), daemon=True)
    reader.start()
    try:  # into its work: training (its bar drawn), reading the archive, stations streaming
        marker = {"train": "%|", "import": "reading"}.get(command)
        end = time.monotonic() + 60
        while time.monotonic() < end and p.poll() is None and (marker not in "".join(chunks) if marker else
                                                                time.monotonic() < end - 56):
            time.sleep(0.05)
        assert p.poll() is None, "".join(chunks)
        p.send_signal(signal.SIGTERM)
        rc = p.wait(30)  # (promptly: 1e6 training steps take hours; a starved machine took 13 s to clean up)
        reader.join(10)
        err = "".join(chunks)
        assert rc == 143 and f"qoq {command.split()[0]}: interrupted (SIGTERM)" in err, (rc, err[-2000:])
        assert "Traceback" not in err, err[-2000:]
        if out.exists():  # nothing half-written: no output, no temp folder of a write (its lock may stay)
            assert [q.name for q in out.iterdir() if not q.name.endswith(".lock")] == []
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if srv is not None:
            srv.close()
