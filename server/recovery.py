"""Opening a live scorer's store: the validation index snapshot (recovered after a crash between its
two renames, checked against the store) and the stored pairs' vectors, maxes and trajectories."""
from __future__ import annotations

import logging
import shutil
import time
from array import array
from dataclasses import dataclass

import numpy as np

from qoq.indexer import live
from qoq.indexer.engine import Engine
from qoq.indexer.errors import CorruptArtefact
from qoq.indexer.index import SETS, ValidationIndex

from .state import _Grow, _Traj, pair_digests
from .store import PairStore

log = logging.getLogger(__name__)


def open_index(store: PairStore, engine: Engine) -> None:
    """Replace ``engine.index`` with the store's validation snapshot (a store's scores depend on it)."""
    ValidationIndex.recover(store.index_dir)  # a crash between a snapshot's two renames
    for tmp in store.dir.glob(f".{store.index_dir.name}.*"):  # a crash inside one: its temp dir (and lock)
        if tmp.is_dir() and not tmp.is_symlink():  # (the store is this process's alone: PairStore locks it)
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
    if store.index_dir.exists():
        store.check_index()
        given = engine.index
        engine.index = ValidationIndex.load(store.index_dir, expect_hash=engine.config_hash)
        engine.index.meta["checkpoint"] = given.meta.get("checkpoint", engine.checkpoint)  # (where it is now: the
        #  store's next snapshot records it, a moved checkpoint too)
        ids = [w for w in SETS if sorted(given.trajectories(w)) != sorted(engine.index.trajectories(w))]
        content = [w for w in SETS if w not in ids and given.content_digest(w) != engine.index.content_digest(w)]
        if ids or content:  # (--index was taken without a word, and its set ignored -- also one with the same
            #  trajectory ids and other vectors: validation demos recorded again under their names)
            what = "" if ids else " (the same trajectory ids, other vectors: demos recorded again?)"
            log.warning("the store %s serves its own validation snapshot (%s), not the --index given (%s)%s: a "
                        "store keeps the set its stored scores were computed with; change it with AddValidation / "
                        "RemoveValidation, or start a new --store", store.dir, _counts(engine.index),
                        _counts(given), what)
        if given.index_config.search() != engine.index.index_config.search():  # (not in the config hash: it was served unsaid)
            log.warning("the store %s searches its validation set as it was built (%s), not as the --index given "
                        "(%s): a store keeps the search its stored scores came from; start a new --store for the "
                        "other", store.dir, engine.index.index_config.describe(), given.index_config.describe())
    elif store.state.n_pairs or store.state.maxes_version:
        # the store's validation snapshot is gone: serving the original index would be a guess
        raise CorruptArtefact(f"{store.index_dir}: the store's validation index snapshot is missing "
                              f"({store.state.n_pairs} stored pairs depend on it)")


def _counts(index: ValidationIndex) -> str:
    return f"{index.n_trajectories('positive')}+/{index.n_trajectories('negative')}- validation trajectories"


@dataclass
class Loaded:
    vec: _Grow | None  # stored projected gradients [n, dim] (None: left on disk)
    codes: _Grow   # trajectory code per row
    steps: _Grow   # step per row
    pos: _Grow     # max inner product with the positive set per row
    neg: _Grow     # ... with the negative set (-inf without one)
    trajs: dict[str, _Traj]


def load(store: PairStore, engine: Engine, keep_vectors: bool = True) -> Loaded:
    """The stored rows and trajectories (their rows, counters); maxes recomputed from the vectors when
    the store's maxes are not those of the current index snapshot. ``keep_vectors=False`` leaves the
    vectors on disk (each block's maxes are recomputed as it is read, where they must be)."""
    st = store.state
    dim = engine.featurizer.dim
    index = engine.index
    # a crash between an index snapshot and the maxes' rewrite: the stored maxes are not the snapshot's
    stale = index.meta.get("store_version", 0) != st.maxes_version
    vec = _Grow(np.zeros((0, dim), np.float32)) if keep_vectors else None
    parts: dict[str, list[np.ndarray]] = {"ids": [np.zeros((0, 2), np.int64)], "maxes": [np.zeros((0, 2))],
                                          "digests": [np.zeros(0, np.uint64)]}
    for block in store.read_blocks():  # (filled block by block: the vectors are never held twice)
        if vec is not None:
            vec.extend(block["vector"])
        elif stale:
            block["maxes"] = np.stack(live.recompute(block["vector"], index), 1)
        parts["ids"].append(block["ids"])
        parts["maxes"].append(block["maxes"])
        parts["digests"].append(pair_digests(block["obs"], block["action"]))
    ids, mx, digests = (np.concatenate(parts[k]) for k in ("ids", "maxes", "digests"))
    if vec is not None and (stale or len(mx) != st.n_pairs):
        pos, neg = live.recompute(vec.data, index)
    else:
        pos, neg = mx[:, 0], mx[:, 1]
    finished, discarded = set(st.finished), set(st.discarded)
    trajs = {tid: _Traj(tid, engine.history, code, finished=tid in finished, discarded=tid in discarded,
                        station=station)
             for code, (tid, station) in enumerate(zip(st.trajectories, st.stations))}
    by_code = list(trajs.values())
    for r, (c, s) in enumerate(ids.tolist()):
        if not (0 <= c < len(by_code)) or s != by_code[c].n:  # rows are appended in step order
            raise CorruptArtefact(f"{store.dir / 'pairs.zarr' / 'ids'}: row {r} (trajectory code {c}, "
                                  f"step {s}) does not continue its trajectory: the store is corrupt")
        by_code[c].rows.append(r)
    now, idle = time.monotonic(), store.idle_at_open
    for t in by_code:
        t.next_step = t.staged = t.n
        t.digests = array("Q", digests[np.asarray(t.rows, np.int64)].tobytes())
        was = idle.get(t.id)  # (idle while earlier runs were up, server/activity.py: not when pairs came since)
        if was is not None and was[1] == t.n and not (t.finished or t.discarded):
            t.last_pair_at = now - was[0]
    return Loaded(vec, _Grow(ids[:, 0]), _Grow(ids[:, 1]), _Grow(pos), _Grow(neg), trajs)
