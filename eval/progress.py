"""Resuming an interrupted ``qoq eval paper``. Each finished seed is written to ``progress/seed_<n>.json``
(seed 0's score arrays beside it, ``seed_0_scores.npz``) under a key of everything its numbers depend on:
the run's settings but the seed count and the rollout workers, the recorded dataset (``data/stats.json``),
the source of ``qoq.indexer`` and ``qoq.eval``, and the versions of torch, numpy, mujoco and robosuite. A rerun in the folder
with the same key takes those seeds as they were and runs the others; progress of another key is set
aside with a word. The folder goes once ``results.json`` is written."""
from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from qoq.indexer.storage import read_json, write_json_atomic

log = logging.getLogger(__name__)
PROGRESS = "progress"
FORMAT = "qoq.paper-progress/1"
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
    for dist in ("mujoco", "robosuite"):  # (the simulator the rollouts run in)
        try:
            h.update(f" {dist} {metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            pass
    return h.hexdigest()[:16]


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


def _nan(d: dict[str, float | None]) -> dict[str, float]:
    return {k: math.nan if v is None else float(v) for k, v in d.items()}  # (strict JSON wrote NaN as null)


def save(out: Path, key: str, r: SeedResult) -> None:
    d = out / PROGRESS
    d.mkdir(exist_ok=True)
    if r.score_dump:  # (before the json: a seed file is only there with its arrays)
        tmp = d / f"seed_{r.seed}_scores.tmp.npz"
        np.savez(tmp, **r.score_dump)
        tmp.replace(d / f"seed_{r.seed}_scores.npz")
    doc = {"format": FORMAT, "key": key, **{k: v for k, v in asdict(r).items() if k != "score_dump"},
           "score_arrays": sorted(r.score_dump)}
    write_json_atomic(d / f"seed_{r.seed}.json", doc)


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
            dump = {}
            if doc["score_arrays"]:
                with np.load(d / f"seed_{seed}_scores.npz") as z:
                    dump = {k: z[k] for k in doc["score_arrays"]}
            done[seed] = SeedResult(seed, doc["record"], {m: _nan(r) for m, r in doc["rankings"].items()},
                                    doc["timings"], doc["ablations"], doc["n_gradient_params"], dump)
        except Exception as e:  # (a damaged file costs its seed, not the run)
            log.warning("%s: unreadable progress (%s: %s): that seed is run again", path, type(e).__name__, e)
    if done:
        log.info("resuming: seed%s %s finished in an earlier run of these settings (%s/); the others are run",
                 "s" if len(done) > 1 else "", ", ".join(map(str, sorted(done))), d)
    return done


def clear(out: Path) -> None:
    shutil.rmtree(out / PROGRESS, ignore_errors=True)
