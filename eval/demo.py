"""``qoq demo``: the whole product on an embedded default, end to end, through the real code paths.

Stages: record a small Can-paired set in MuJoCo -> train the built-in policy (``qoq train``'s code)
-> build the validation index (``qoq index build``'s code) -> start ``qoq serve`` as a background
process on a free localhost port -> stream the training demos through it from several simulated
teleop stations at 20 Hz with a live table -> final ranking, curation accuracy against the
simulator's labels, and a report folder (PNG plots + ``report.md``). The server is always stopped.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from qoq.client.launch import NotListening, wait_listening
from qoq.indexer.config import ProjectorConfig
from qoq.indexer.errors import InvalidInput
from qoq.indexer.engine import Engine
from qoq.indexer.featurize import check_proj_dim, gradient_params
from qoq.indexer.policies import build, save_checkpoint
from qoq.indexer.scoring import rank_key
from qoq.indexer.index import check_replaceable as check_index_replaceable
from qoq.indexer.files import read_json, refuse_to_replace, write_json_atomic
from qoq.indexer.storage import check_replaceable, write_zarr
from qoq.indexer.train import TrainConfig, train_policy
from qoq.indexer.trajectory import Trajectory

from .env import policy_kwargs
from .folders import check_own_folder, mark_folder
from .metrics import curation_accuracy


@dataclass(frozen=True)
class DemoConfig:
    pairs: int = 12
    n_validation: int = 4
    seed: int = 0
    policy: str = "transformer"
    width: int = 64
    history: int = 4
    train_steps: int = 800
    proj_dim: int | None = 4096  # None: exact gradients
    stations: int = 8
    hz: float = 20.0

    def policy_kwargs(self) -> dict:
        return policy_kwargs(self.policy, self.width, self.history)

    def gradient_params(self) -> int:
        """The gradient size of the policy's default layers (what ``proj_dim`` projects)."""
        return gradient_params(build(self.policy, seed=self.seed, **self.policy_kwargs()))


class StageError(RuntimeError):
    pass


class Stages:
    """Prints one line per stage with its wall time; remembers the timings for the report."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    def run(self, name: str, fn, *args, **kw):
        print(f"==> {name}", flush=True)
        t0 = time.perf_counter()
        try:
            out = fn(*args, **kw)
        except Exception as e:
            raise StageError(f"stage '{name}' failed: {type(e).__name__}: {e}") from e
        self.times[name] = time.perf_counter() - t0
        print(f"    done in {self.times[name]:.1f} s", flush=True)
        return out


def start_server(index_dir: Path, store_dir: Path, log_path: Path, timeout: float = 120.0,
                 started: list[subprocess.Popen] | None = None) -> tuple[subprocess.Popen, str]:
    """``qoq serve --port 0 --insecure`` in the background; returns the process and HOST:PORT. The process is
    appended to ``started`` as soon as it exists, for the caller's ``finally`` to stop (an interrupt right
    after this returned left it running: it is in its own session, where no Ctrl-C reaches it). It stops by
    itself when this process dies, SIGKILL included: its stdin is a pipe only this process holds
    (``--stop-on-stdin-eof``)."""
    cmd = [sys.executable, "-m", "qoq.cli", "serve", "--index", str(index_dir), "--store", str(store_dir),
           "--port", "0", "--insecure", "--stop-on-stdin-eof"]
    log = open(log_path, "w")
    held = _HeldInterrupts()
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                                start_new_session=True)
    except BaseException:  # (a Ctrl-C held meanwhile is raised over the failure, which it carries as context)
        held.release()
        raise
    try:  # (from right after the start: an interrupt while the reader thread started left the server running,
        #  until it saw its stdin close -- after it had loaded: the CI caught it once)
        if started is not None:
            started.append(proc)
        held.release()  # (an interrupt while Popen waited for the exec: raised here, where the server is stopped)
        return proc, wait_listening(proc, timeout)
    except NotListening as e:
        stop_server(proc)
        raise StageError(f"{e}; see {log_path}") from None
    except BaseException:  # interrupted while it starts: it runs in its own session, so stop it here
        stop_server(proc)
        raise


class _HeldInterrupts:
    """SIGINT / SIGTERM / SIGHUP held from here to :meth:`release`, which raises the first by its own handler.
    One that came while ``Popen`` waited for the child's exec lost the process: Popen re-raised without it,
    and the server ran on, in its own session, until it had loaded and seen its stdin close (a review)."""

    def __init__(self) -> None:
        self.got: list[tuple[int, object]] = []
        self.before: dict[int, object] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)):
                if sig is not None and callable(signal.getsignal(sig)):  # (one that raises: not SIG_DFL / SIG_IGN)
                    self.before[sig] = signal.signal(sig, self._hold)

    def _hold(self, signum: int, frame: object) -> None:
        self.got.append((signum, frame))

    def release(self) -> None:
        before, self.before = self.before, {}
        for sig, h in before.items():
            signal.signal(sig, h)
        if self.got:
            signum, frame = self.got[0]
            self.got = []
            before[signum](signum, frame)


def stop_server(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL to its process group after 10 s -- also when the wait is interrupted."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
    if proc.stdin is not None and not proc.stdin.closed:
        proc.stdin.close()


class LiveTable:
    """Per-trajectory running state, redrawn in place on a terminal (a line summary otherwise)."""

    def __init__(self, ids: Sequence[str], budget: int, tty: bool) -> None:
        self.rows = {t: {"steps": 0, "mean": float("nan"), "done": False} for t in ids}
        self.budget, self.tty = budget, tty
        self.lock = threading.Lock()
        self._lines = 0

    def update(self, tid: str, steps: int, mean: float, done: bool = False) -> None:
        with self.lock:
            finished = done and not self.rows[tid]["done"]
            self.rows[tid].update(steps=steps, mean=mean, done=done or self.rows[tid]["done"])
            if finished and not self.tty:  # a log, not a terminal: one line as each demonstration finishes
                n_done = sum(r["done"] for r in self.rows.values())
                sys.stdout.write(f"{n_done}/{len(self.rows)} demonstrations finished ({tid}: {steps} steps, "
                                 f"score {mean:+.4f}); budget keeps the top {self.budget}\n")
                sys.stdout.flush()

    def render(self, final: bool = False) -> str:
        with self.lock:
            seen = [(t, r) for t, r in self.rows.items() if r["steps"]]
        order = sorted(seen, key=lambda x: rank_key(x[0], x[1]["mean"]))  # (the server's order: ties by id, NaN last)
        n_done = sum(r["done"] for _, r in seen)
        out = [f"{'rank':>4}  {'trajectory':<12} {'steps':>5} {'running mean':>12}  decision",
               f"{'-' * 4}  {'-' * 12} {'-' * 5} {'-' * 12}  {'-' * 8}"]
        for k, (t, r) in enumerate(order):
            keep = "keep" if k < self.budget and r["mean"] == r["mean"] else "drop"
            state = "" if r["done"] else " (recording)"
            out.append(f"{k + 1:4d}  {t:<12} {r['steps']:5d} {r['mean']:+12.4f}  {keep}{state}")
        out.append(f"{n_done}/{len(self.rows)} demonstrations finished; budget keeps the top {self.budget}")
        return "\n".join(out)

    def draw(self) -> None:
        """Redraw the table in place (on a terminal; a log gets its lines from :meth:`update`)."""
        if not self.tty:
            return
        text = self.render()
        sys.stdout.write((f"\033[{self._lines}F\033[J" if self._lines else "") + text + "\n")
        self._lines = text.count("\n") + 1
        sys.stdout.flush()


def stream_demos(addr: str, demos: Sequence[Trajectory], stations: int, hz: float, table: LiveTable) -> dict[str, list[float]]:
    """Each station thread takes the next demo and streams it pair by pair at ``hz``
    (:func:`qoq.client.replay.replay`, as ``qoq stream``); returns each demo's streamed pair scores."""
    from qoq.client import connect
    from qoq.client.replay import replay

    client = connect(addr)
    scores: dict[str, list[float]] = {d.trajectory_id: [] for d in demos}

    def on_score(_k: int, tid: str, r) -> None:
        scores[tid].append(r.score)  # (one station per demo: no lock needed)
        table.update(tid, int(r.n_pairs), r.running_mean)

    def on_finish(_k: int, tid: str, f) -> None:
        table.update(tid, int(f.trajectory.n_pairs), f.trajectory.score, done=True)

    try:
        sent = [(d.trajectory_id, d.obs, d.action, *([d.context] if d.context is not None and len(d.context) else []))
                for d in demos]  # (a demo cut from a longer recording streams with its context, as it is ranked)
        res = replay(client, sent, stations, hz, 1, on_score, on_finish, on_tick=table.draw)
    finally:
        client.close()
    table.draw()
    if res.errors:
        raise RuntimeError(f"{len(res.errors)} streams failed, e.g. {res.errors[0]}")
    return scores


MARKER = "qoq_demo.json"  # in every folder qoq demo writes: a folder with it may be written again
_FOLDERS, _FILES = ("data", "index", "store", "report"), ("policy.pt", "server.log", MARKER)


def check_out(out: Path) -> None:
    """Before minutes of work: ``out`` is absent, empty, or a folder an earlier ``qoq demo`` wrote (its
    :data:`MARKER`), whose outputs it replaces; anything else is refused, so no file of the user's is
    overwritten or deleted. A server an earlier demo left running (killed with SIGKILL) still holds the
    store: refused too."""
    check_own_folder(out, MARKER, "qoq demo", _demo_before_marker)
    for name in _FOLDERS:
        if (out / name).exists() and not (out / name).is_dir():
            raise InvalidInput(f"{out / name} is a file where qoq demo writes a folder: move it away")
    for name in _FILES:
        if (out / name).is_dir():
            raise InvalidInput(f"{out / name} is a folder where qoq demo writes a file: move it away")
    refuse_to_replace(out / "store", "pair store (written by qoq demo)", _pair_store)
    check_index_replaceable(out / "index")
    for name in ("train.zarr", "validation_grasp_move.zarr"):
        check_replaceable(out / "data" / name)
    pid = _store_holder(out / "store")
    if pid is not None:
        raise InvalidInput(f"{out / 'store'} is held by a running qoq serve (pid {pid or '?'}; an earlier demo's, "
                           "killed?): stop that process first")


def _demo_before_marker(out: Path) -> bool:
    """A folder ``qoq demo`` wrote before it marked its folders: only its outputs, a QoQ index and a pair store."""
    if not {p.name for p in out.iterdir()} <= set(_FOLDERS + _FILES) or not _pair_store(out / "store"):
        return False
    try:
        check_index_replaceable(out / "index")
    except InvalidInput:
        return False
    return (out / "index" / "index.json").is_file()


def _pair_store(p: Path) -> bool:
    try:
        return str(read_json(p / "state.json", "store state").get("format", "")).startswith("qoq.pair_store/")
    except Exception:  # noqa: BLE001 -- unreadable: not one of ours
        return False


def _store_holder(store: Path) -> str | None:
    """The pid (possibly '') of a server holding the store's lock (qoq serve flocks ``store/lock`` and writes
    its pid there while it runs), or None."""
    try:
        import fcntl
    except ImportError:  # (no flock: nothing to ask)
        return None
    try:
        fd = os.open(store / "lock", os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None
    except OSError:
        return os.read(fd, 32).decode(errors="replace").strip()
    finally:
        os.close(fd)


def run_demo(cfg: DemoConfig, out: Path) -> int:
    from .paired import grasp_and_move_only, make_paired
    from .report import score_plots

    out = Path(out)
    data = out / "data"
    check_out(out)
    kw = cfg.policy_kwargs()
    check_proj_dim(cfg.proj_dim, cfg.gradient_params())  # (a shape that cannot be built too: before recording)
    mark_folder(out, MARKER, "qoq.demo_folder", config=asdict(cfg))
    st = Stages()
    train, val, stats = st.run(f"record {cfg.pairs} good/bad demo pairs + {cfg.n_validation} validation demos in MuJoCo",
                               make_paired, cfg.pairs, cfg.n_validation, cfg.seed, True, return_stats=True)
    val_gm = [grasp_and_move_only(t) for t in val]
    write_zarr(data / "train.zarr", train)
    write_zarr(data / "validation_grasp_move.zarr", val_gm)

    def _train() -> Path:
        policy = build(cfg.policy, seed=cfg.seed, **kw)
        res = train_policy(policy, train, TrainConfig(steps=cfg.train_steps, seed=cfg.seed))
        print(f"    BC loss {res.first:.3f} -> {res.last:.3f}")
        return save_checkpoint(policy, out / "policy.pt")

    ckpt = st.run(f"train the {cfg.policy} policy on all {len(train)} demos", _train)

    def _index() -> Engine:
        eng = Engine.create(cfg.policy, ckpt, projector=ProjectorConfig(cfg.proj_dim, cfg.seed))
        eng.add_validation(val_gm, progress=True)
        eng.save(out / "index")
        return eng

    eng = st.run("build the validation index (grasp-and-move part of the validation demos)", _index)
    store = out / "store"
    if store.exists():
        import shutil

        shutil.rmtree(store)
    server: list[subprocess.Popen] = []
    try:
        _, addr = st.run("start the gRPC server in the background", start_server, out / "index", store,
                         out / "server.log", started=server)
        print(f"    listening on {addr}")
        table = LiveTable([t.trajectory_id for t in train], len(train) // 2, sys.stdout.isatty())
        rate = f"at {cfg.hz:g} Hz" if cfg.hz else "as fast as the server answers"
        streamed = st.run(f"stream {len(train)} demos from {min(cfg.stations, len(train))} teleop stations {rate}",
                          stream_demos, addr, train, cfg.stations, cfg.hz, table)
        from qoq.client import connect

        with connect(addr) as client:
            ranking = client.ranking()
            info = client.info()
    finally:
        for proc in server:
            stop_server(proc)
    code = server[0].returncode
    print(f"    server stopped (exit code {code})")
    if code != 0:  # (its last fold or commit failed: what it acknowledged may not all be in the store)
        print(f"qoq demo: the server exited with code {code}; see {out / 'server.log'}", file=sys.stderr)

    labels = {t.trajectory_id: bool(t.success) for t in train}
    modes = {t.trajectory_id: t.meta.get("mode", "?") for t in train}  # how the script meant it (labels: simulator)
    kept = [r for r in ranking if r.in_budget]
    lengths = {t.trajectory_id: len(t) for t in train}
    acc = curation_accuracy({r.trajectory_id: lengths[r.trajectory_id] for r in kept}, labels)
    all_acc = curation_accuracy(lengths, labels)
    # the offline engine must agree with what the server computed while streaming
    offline = {r.trajectory_id: r.score for r in eng.rank(train, len(kept))[0]}
    max_diff = max(abs(offline[r.trajectory_id] - r.score) for r in ranking)

    report = out / "report"
    (report).mkdir(exist_ok=True)
    pair_scores = np.concatenate([np.asarray(streamed[t.trajectory_id]) for t in train])
    score_plots(report, train, pair_scores, budget=len(kept))  # (the server's cut, not the default N's)
    _ranking_plot(report / "ranking.png", ranking, labels)
    summary = {"config": asdict(cfg), "server": addr, "config_hash": info.config_hash,
               "curation_accuracy": acc, "all_data_accuracy": all_acc, "kept": [r.trajectory_id for r in kept],
               "ranking": [{"trajectory_id": r.trajectory_id, "score": r.score, "rank": r.rank, "n_pairs": r.n_pairs,
                            "keep": r.in_budget, "success": labels[r.trajectory_id], "mode": modes[r.trajectory_id]}
                           for r in ranking],
               "scripted_success_rate": stats["scripted_success_rate"], "offline_vs_streamed_max_abs_diff": max_diff,
               "stage_seconds": st.times}
    write_json_atomic(report / "summary.json", summary)
    _report_md(report / "report.md", summary, ranking, labels)
    print("\nFinal ranking (streamed scores; label from the simulator):")
    for r in ranking:
        print(f"  {r.rank:3d}  {r.trajectory_id:<10} {r.score:+.4f}  {'KEEP' if r.in_budget else 'drop'}  "
              f"{'success' if labels[r.trajectory_id] else 'FAILED'}  ({modes[r.trajectory_id]})")
    print(f"\nCuration accuracy: {100 * acc:.1f} % of kept pairs come from successful demos "
          f"(all data: {100 * all_acc:.1f} %). Kept: {', '.join(summary['kept'])}")
    print(f"Offline re-ranking agrees with the streamed scores to {max_diff:.2e}.")
    print(f"Report: {report / 'report.md'} (plots: score_distribution.png, score_curves.png, ranking.png)")
    return 0 if code == 0 else 1


def _ranking_plot(path: Path, ranking, labels: dict[str, bool]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, a = plt.subplots(figsize=(max(6, 0.35 * len(ranking)), 4))
    a.bar(range(len(ranking)), [r.score for r in ranking],
          color=["C2" if labels[r.trajectory_id] else "C3" for r in ranking])
    cut = sum(r.in_budget for r in ranking)
    a.axvline(cut - 0.5, color="k", ls=":")
    a.set_xticks(range(len(ranking)), [r.trajectory_id for r in ranking], rotation=70, fontsize=8)
    a.set_ylabel("trajectory score")
    a.set_title("Ranking (green: successful, red: failed; dotted: keep / drop)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _report_md(path: Path, s: dict, ranking, labels: dict[str, bool]) -> None:
    lines = ["# QoQ demo report", "",
             f"Server {s['server']} (config {s['config_hash']}); {len(ranking)} demonstrations streamed.", "",
             f"**Curation accuracy {100 * s['curation_accuracy']:.1f} %** of the kept pairs come from successful "
             f"demos (all data: {100 * s['all_data_accuracy']:.1f} %). Offline `qoq rank` agrees with the streamed "
             f"scores to {s['offline_vs_streamed_max_abs_diff']:.1e}.", "",
             "| rank | trajectory | score | pairs | decision | simulator |", "|---|---|---|---|---|---|"]
    lines += [f"| {r.rank} | {r.trajectory_id} | {r.score:+.4f} | {r.n_pairs} | {'keep' if r.in_budget else 'drop'} | "
              f"{'success' if labels[r.trajectory_id] else 'failed'} |" for r in ranking]
    lines += ["", "![score distribution](score_distribution.png)", "", "![per-step scores](score_curves.png)", "",
              "![ranking](ranking.png)", "", "Stage wall times: " +
              ", ".join(f"{k.split(' ')[0]} {v:.0f} s" for k, v in s["stage_seconds"].items())]
    path.write_text("\n".join(lines) + "\n")
