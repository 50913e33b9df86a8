"""Resuming an interrupted ``qoq eval paper``. Each finished seed is written to ``progress/seed_<n>.json``
(seed 0's score arrays beside it, ``seed_0_<key>.npz``) under a key of everything its numbers depend on:
the run's settings but the seed count and the rollout workers, the recorded dataset (``data/stats.json``),
the source of ``qoq.indexer`` and ``qoq.eval``, the versions of torch, numpy, mujoco and robosuite, and the
device (CPU, or which GPU and CUDA). A rerun in the folder with the same key takes those seeds as they were
and runs the others; progress of another key is set aside with a word. Once a run's ``results.json`` is
written the progress of other keys goes; its own stays, so a rerun with more ``--seeds`` runs only the new ones
and an identical rerun none (every seed was run again: the adopter's walkthrough)."""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from qoq.indexer.files import atomic_path, read_json, stale_temp

log = logging.getLogger(__name__)
PROGRESS = "progress"
FORMAT = "qoq.paper-progress/2"
NOT_IN_KEY = ("seeds", "rollout_workers")  # (seed n's numbers are the same whatever the seed count)


def _sources() -> list[Path]:
    import qoq.eval
    import qoq.indexer

    return [p for pkg in (qoq.indexer, qoq.eval) for p in sorted(Path(pkg.__file__).parent.rglob("*.py"))]


def resume_key(cfg: object, stats_path: Path) -> str:
    import torch

    h = hashlib.sha256(json.dumps({k: v for k, v in asdict(cfg).items() if k not in NOT_IN_KEY}, sort_keys=True,
                                  default=list).encode())
    h.update(stats_path.read_bytes())
    for p in _sources():
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    h.update(f"torch {torch.__version__} numpy {np.__version__}".encode())
    h.update((f" cuda {torch.version.cuda} {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else
              " cpu").encode())  # (training and featurizing take a GPU when there is one: other numerics)
    for dist in ("mujoco", "robosuite"):  # (the simulator the rollouts run in)
        try:
            h.update(f" {dist} {metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            pass
    return h.hexdigest()[:16]


def provenance() -> dict:
    """What a results.json was made by: the command line, QoQ's git commit (and whether its checkout had changes;
    absent outside a git checkout) and the versions the resume key covers (its hash alone named none of them)."""
    import subprocess
    import sys

    import torch

    out: dict = {"command": sys.argv[:], "python": sys.version.split()[0],
                 "versions": {"torch": torch.__version__, "numpy": np.__version__}}
    for dist in ("mujoco", "robosuite", "faiss-cpu"):
        try:
            out["versions"][dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    out["device"] = (f"cuda {torch.version.cuda} {torch.cuda.get_device_name(0)}" if torch.cuda.is_available()
                     else "cpu")
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10)
        if commit.returncode == 0:
            out["git_commit"] = commit.stdout.strip()
            status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, timeout=10)
            out["git_changes"] = bool(status.stdout.strip()) if status.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return out


@dataclass
class SeedResult:
    """What one seed adds to the results (seed 0 also the ablations and the score arrays of the plots)."""

    seed: int
    record: dict
    rankings: dict[str, dict[str, float]]
    timings: dict[str, float]
    ablations: dict | None = None
    n_gradient_params: int | None = None
    score_dump: dict[str, np.ndarray] = field(default_factory=dict)


def save(out: Path, key: str, r: SeedResult) -> None:
    """Seed ``r.seed``'s file (NaN and infinities kept as such: a strict JSON null came back as None, which
    the means of a resumed run could not take)."""
    d = out / PROGRESS
    d.mkdir(exist_ok=True)
    arrays = f"seed_{r.seed}_{key}.npz" if r.score_dump else None  # (by key: never another run's arrays)
    if arrays:
        with atomic_path(d / arrays) as tmp, open(tmp, "wb") as f:  # (removed when the write fails: a full disk)
            np.savez(f, **r.score_dump)
    doc = {"format": FORMAT, "key": key, **{k: v for k, v in asdict(r).items() if k != "score_dump"},
           "score_arrays": {"file": arrays, "names": sorted(r.score_dump)}}
    with atomic_path(d / f"seed_{r.seed}.json") as tmp:  # (not write_json_atomic: strict JSON, keys sorted --
        tmp.write_text(json.dumps(doc))                   # the ablation tables' row order is the dicts' order)


def load(out: Path, key: str, seeds: int) -> dict[int, SeedResult]:
    """The finished seeds below ``seeds`` recorded under ``key``; any other progress is set aside (logged)."""
    d = out / PROGRESS
    done: dict[int, SeedResult] = {}
    if not d.is_dir():
        return done
    for path in sorted(d.glob("seed_*.json")):
        try:
            doc = read_json(path, "paper run progress")
            seed = int(doc["seed"])
            if doc.get("format") != FORMAT or doc.get("key") != key:
                log.info("%s: progress of other settings, data or code: seed %d is run again", path, seed)
                continue
            if seed >= seeds:
                continue
            dump, arrays = {}, doc["score_arrays"]
            if arrays["file"]:
                with np.load(d / arrays["file"]) as z:
                    dump = {k: z[k] for k in arrays["names"]}
            done[seed] = SeedResult(seed, doc["record"], doc["rankings"], doc["timings"], doc["ablations"],
                                    doc["n_gradient_params"], dump)
        except Exception as e:  # (a damaged file costs its seed, not the run)
            log.warning("%s: unreadable progress (%s: %s): that seed is run again", path, type(e).__name__, e)
    if done:
        log.info("resuming: seed%s %s finished in an earlier run of these settings (%s/); the others are run",
                 "s" if len(done) > 1 else "", ", ".join(map(str, sorted(done))), d)
    return done


def clear(out: Path, key: str | None = None) -> None:
    """Remove the progress of every seed; or, once a run under ``key`` wrote its results, all but that key's
    seeds (a rerun, or a longer one, of the same key takes them). Never raises: it runs after the results are
    written."""
    d = out / PROGRESS
    if key is None:
        shutil.rmtree(d, ignore_errors=True)
        return
    if not d.is_dir():
        return
    keep: set[str] = set()
    for path in d.iterdir():
        if not path.is_file():
            continue
        doc = None
        if path.name.startswith("seed_") and path.suffix == ".json":
            try:
                doc = json.loads(path.read_text())
                stays = doc.get("key") == key and isinstance(doc["seed"], int)
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                stays = False
            if stays:
                keep.add(path.name)
                arrays = (doc.get("score_arrays") or {}).get("file")
                if isinstance(arrays, str):
                    keep.add(arrays)
    for path in d.iterdir():
        if path.is_file() and path.name not in keep and (path.suffix in (".json", ".npz") or stale_temp(path)):
            try:
                path.unlink()
            except OSError:
                pass
    try:
        d.rmdir()  # (when nothing stays)
    except OSError:
        pass
