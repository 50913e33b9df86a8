"""The validation index: FAISS inner-product indexes over unit gradient vectors of the positive
(good demonstrations, successful rollouts) and the negative (failed rollouts) validation sets.

Each vector's FAISS id maps back to (set, trajectory id, step). Searches may run concurrently;
mutations (add/remove) are exclusive. ``save`` writes a snapshot atomically (temp dir + rename;
see :mod:`qoq.indexer.snapshot`).

Index types (:class:`IndexConfig`, recorded in the manifest): every set always keeps an exact
flat store (``IndexIDMap2(IndexFlatIP)``: the vectors, ``vectors()``, ``mean_ip``, removal), and
the raw gradient norm of each vector added from its pairs (``mean_ip`` weighs by them).
``kind="flat"`` searches it directly (exact). ``"ivf"`` and ``"hnsw"`` add an approximate
accelerator for ``max_ip``, built lazily from the stored vectors at the first search:

* IVF (``IndexIVFFlat``, inner product): k-means trained on the whole set with
  ``min(nlist, n // 39)`` lists (exact search while that is < 2), searched with ``nprobe`` lists;
  adds and removals update it in place; it is retrained when the set has grown 4x since training.
* HNSW (``IndexHNSWFlat``, M = ``hnsw_m``, ``ef_search``): adds go in place; FAISS HNSW cannot
  remove ids, so a removal drops the graph and it is rebuilt from the stored vectors at the next
  search.

Queries an accelerator returns no neighbour for (empty IVF lists) fall back to the exact store.
The accelerator costs about one more copy of the vectors in memory and on disk.
"""
from __future__ import annotations

import hashlib
import os
import threading
from pathlib import Path

import faiss
import numpy as np

from . import snapshot
from .errors import EmptyIndex, InvalidInput, NotFound
from .flat import flat_max_ip
from .rwlock import RWLock
from .snapshot import check_replaceable  # noqa: F401 -- re-exported (qoq index build)
from .vector_sets import KINDS, SETS, IndexConfig, IndexKind, VectorSet  # noqa: F401 -- re-exported

IVF_MIN_POINTS_PER_LIST = 39  # FAISS's k-means warns below this
IVF_RETRAIN_GROWTH = 4


def check_validation_vectors(vectors: np.ndarray, trajectory_id: str) -> None:
    """Validation vectors are unit vectors. A zero one (its pair's loss has no gradient w.r.t. the chosen
    layers) would put a floor of 0 under every pair's max, and NaN/Inf no max at all: refused."""
    v = np.asarray(vectors, dtype=np.float32)
    if not np.isfinite(v).all():
        raise InvalidInput(f"validation trajectory {trajectory_id!r}: its vectors contain NaN/Inf")
    zero = int((np.linalg.norm(v.reshape(len(v), -1), axis=1) < 0.5).sum()) if len(v) else 0
    if zero:
        raise InvalidInput(f"validation trajectory {trajectory_id!r}: {zero} of its {len(v)} pairs have a zero "
                           "gradient w.r.t. the chosen layers (nothing flows back to them for those pairs: choose "
                           "other layers); nothing was added")


class ValidationIndex:
    def __init__(self, dim: int, config_hash: str, meta: dict | None = None,
                 index_config: IndexConfig | None = None) -> None:
        self.dim = dim
        self.config_hash = config_hash
        self.meta = dict(meta or {})
        self._sets = {s: VectorSet(faiss.IndexIDMap2(faiss.IndexFlatIP(dim)), {}) for s in SETS}
        self._next_id = 0
        self.lock = RWLock()
        self._ann_lock = threading.Lock()
        self.index_config = index_config or IndexConfig()

    def set_index_config(self, config: IndexConfig) -> None:
        """Switch the search structure (the stored vectors are kept; accelerators are rebuilt lazily)."""
        with self.lock.write():
            self.index_config = config
            for s in self._sets.values():
                s.ann, s.trained_on, s.info = None, 0, {}

    def rebuild(self, which: str | None = None) -> None:
        """Build (or retrain) the accelerator now instead of at the next search."""
        with self.lock.read(), self._ann_lock:
            for name in [which] if which else SETS:
                self._sets[name].ann = None
                self._ensure_ann(self._sets[name])

    def ann_info(self, which: str = "positive") -> dict:
        """What the last accelerator build did (kind, effective nlist, size it was trained on)."""
        return dict(self._sets[which].info)

    # ---- queries -------------------------------------------------------------------------
    def size(self, which: str = "positive") -> int:
        return self._sets[which].index.ntotal

    def trajectories(self, which: str = "positive") -> list[str]:
        with self.lock.read():
            return sorted(self._sets[which].n_rows)

    def holds(self, trajectory_id: str, which: str = "positive") -> bool:
        with self.lock.read():
            return trajectory_id in self._sets[which].n_rows

    def max_ip(self, queries: np.ndarray, which: str = "positive") -> np.ndarray:
        """Max inner product of each query with the set (the paper's eq. 6)."""
        q = self._check(queries)
        with self.lock.read():
            s = self._sets[which]
            if s.index.ntotal == 0:
                raise EmptyIndex(f"the {which} validation set is empty")
            with self._ann_lock:
                ann = self._ensure_ann(s)
            if ann is None:
                return flat_max_ip(s.index, q)
            d, lab = ann.search(q, 1)
            out = d[:, 0].astype(np.float64)
            miss = lab[:, 0] < 0
            if miss.any():  # e.g. every probed IVF list empty: answer exactly
                out[miss] = flat_max_ip(s.index, q[miss])
        return out

    def mean_ip(self, queries: np.ndarray, which: str = "positive") -> np.ndarray:
        """Averaged influence (the paper's eq. 4 / Sec. IV Step 1, the baseline that max scoring replaces): each query's
        inner product with the normalised gradient of the whole set's loss, ``sum_j P(grad_j)``, which
        is ``sum_j |P(grad_j)| v_j`` of the stored unit vectors ``v_j`` and their raw norms (computed
        once per state of the set)."""
        q = self._check(queries)
        with self.lock.read():
            s = self._sets[which]
            if s.index.ntotal == 0:
                raise EmptyIndex(f"the {which} validation set is empty")
            direction = s.mean_direction
            if direction is None:
                direction = s.mean_direction = self._mean_direction(s, which)
        return q.astype(np.float64) @ direction

    def _mean_direction(self, s: VectorSet, which: str) -> np.ndarray:
        v, ids = self._vectors_ids(s)
        w = np.fromiter((s.norms.get(i, np.nan) for i in ids.tolist()), np.float64, len(ids))
        if np.isnan(w).any():
            missing = sorted({s.rows[i][0] for i in ids[np.isnan(w)].tolist()})
            raise InvalidInput(f"mean influence needs the raw gradient norms of the {which} validation pairs; "
                               f"{len(missing)} trajectories have none ({', '.join(map(repr, missing[:5]))}"
                               f"{', ...' if len(missing) > 5 else ''}): they were added from stored vectors, or "
                               "to an index saved before QoQ kept norms; remove them and add them again from "
                               "their pairs")
        total = np.zeros(self.dim, np.float64)
        for lo in range(0, len(v), 4096):  # (float64 blocks: no n x dim float64 copy)
            total += w[lo:lo + 4096] @ v[lo:lo + 4096].astype(np.float64)
        return total / max(float(np.linalg.norm(total)), 1e-300)

    def vectors(self, which: str = "positive") -> np.ndarray:
        return self._vectors_ids(self._sets[which])[0]

    def content_digest(self, which: str = "positive") -> str:
        """sha256 of a set's rows -- (trajectory id, step, gradient norm, vector) in (id, step) order: two sets
        that score alike give the same digest, whatever order their trajectories were added in."""
        with self.lock.read():
            s = self._sets[which]
            v, ids = self._vectors_ids(s)
            h = hashlib.sha256()
            for i in sorted(range(len(ids)), key=lambda i: s.rows[int(ids[i])]):
                fid = int(ids[i])
                t, step = s.rows[fid]
                h.update(f"{len(t)}:{t}:{step}:{s.norms.get(fid, 0.0)!r}:".encode())
                h.update(np.ascontiguousarray(v[i], dtype=np.float32).tobytes())
        return h.hexdigest()

    def _vectors_ids(self, s: VectorSet) -> tuple[np.ndarray, np.ndarray]:
        """All stored vectors and their ids, in insertion order (the order of ``rows``)."""
        ids = np.fromiter(s.rows.keys(), dtype=np.int64, count=len(s.rows))
        if len(ids) == 0:
            return np.zeros((0, self.dim), np.float32), ids
        internal = faiss.vector_to_array(s.index.id_map)
        allv = s.index.index.reconstruct_n(0, s.index.ntotal)
        pos = np.empty(int(internal.max()) + 1, np.int64)
        pos[internal] = np.arange(len(internal))
        return allv[pos[ids]], ids

    # ---- approximate search structures ----------------------------------------------------------
    def _ensure_ann(self, s: VectorSet) -> faiss.Index | None:
        """The accelerator for ``s`` (building or retraining it if needed), or None for exact search."""
        cfg = self.index_config
        n = s.index.ntotal
        if cfg.kind == "flat" or n == 0:
            return None
        if cfg.kind == "ivf":
            nlist = min(cfg.nlist, n // IVF_MIN_POINTS_PER_LIST)
            if nlist < 2:
                s.ann, s.info = None, {"kind": "ivf", "exact_fallback": True, "ntotal": n}
                return None
            if s.ann is not None and n <= IVF_RETRAIN_GROWTH * max(1, s.trained_on):
                if s.ann.nprobe != min(cfg.nprobe, s.ann.nlist):  # e.g. after loading
                    s.ann.nprobe = min(cfg.nprobe, s.ann.nlist)
                return s.ann
            v, ids = self._vectors_ids(s)
            ann = faiss.IndexIVFFlat(faiss.IndexFlatIP(self.dim), self.dim, nlist, faiss.METRIC_INNER_PRODUCT)
            ann.cp.seed = 1234
            ann.train(v)
            ann.add_with_ids(v, ids)
            ann.nprobe = min(cfg.nprobe, nlist)
            s.ann, s.trained_on, s.info = ann, n, {"kind": "ivf", "nlist": nlist, "trained_on": n}
            return ann
        if s.ann is None:
            v, _ = self._vectors_ids(s)
            ann = faiss.IndexHNSWFlat(self.dim, cfg.hnsw_m, faiss.METRIC_INNER_PRODUCT)
            ann.hnsw.efConstruction = cfg.ef_construction
            ann.add(v)
            s.ann, s.trained_on, s.info = ann, n, {"kind": "hnsw", "M": cfg.hnsw_m, "built_on": n}
        if s.ann.hnsw.efSearch != cfg.ef_search:
            s.ann.hnsw.efSearch = cfg.ef_search
        return s.ann

    def _ann_add(self, s: VectorSet, v: np.ndarray, ids: np.ndarray) -> None:
        if s.ann is None:
            return
        if isinstance(s.ann, faiss.IndexIVF):
            s.ann.add_with_ids(v, ids)
        else:  # HNSW holds vectors in insertion order, like ``rows``
            s.ann.add(v)

    def _ann_remove(self, s: VectorSet, ids: list[int]) -> None:
        if s.ann is None:
            return
        if isinstance(s.ann, faiss.IndexIVF):
            s.ann.remove_ids(np.asarray(ids, dtype=np.int64))
        else:  # FAISS HNSW cannot remove: rebuilt from the stored vectors at the next search
            s.ann, s.info = None, {**s.info, "stale": True}

    def copy(self) -> "ValidationIndex":
        """An independent copy of both sets (vectors, rows, accelerators): a long job scores against
        one state of the validation sets while the original keeps changing."""
        out = ValidationIndex(self.dim, self.config_hash, self.meta, self.index_config)
        with self.lock.read(), self._ann_lock:
            out._next_id = self._next_id
            for name, s in self._sets.items():
                out._sets[name] = VectorSet(faiss.clone_index(s.index), dict(s.rows),
                                       None if s.ann is None else faiss.clone_index(s.ann), s.trained_on, dict(s.info),
                                       dict(s.norms))
        return out

    def n_trajectories(self, which: str = "positive") -> int:
        return len(self._sets[which].n_rows)

    # ---- mutation ------------------------------------------------------------------------
    def add(self, vectors: np.ndarray, trajectory_id: str, steps: np.ndarray | None = None, which: str = "positive",
            norms: np.ndarray | None = None) -> np.ndarray:
        """``norms``: the raw (projected) gradient norm of each vector, which mean influence weighs by;
        without them the trajectory serves max scoring only."""
        v = self._check(vectors)
        if which not in SETS:
            raise InvalidInput(f"validation set must be one of {SETS}, got {which!r}")
        if not len(v):  # (it would count in the set's weight with no vector to match)
            raise InvalidInput(f"validation trajectory {trajectory_id!r} has no vectors")
        check_validation_vectors(v, trajectory_id)
        steps = np.arange(len(v)) if steps is None else np.asarray(steps)
        if norms is not None:
            norms = np.asarray(norms, np.float64).reshape(-1)
            if len(norms) != len(v) or not np.isfinite(norms).all() or (norms <= 0).any():
                raise InvalidInput(f"validation trajectory {trajectory_id!r}: {len(norms)} gradient norms for "
                                   f"{len(v)} vectors, each must be finite and > 0")
        with self.lock.write():
            s = self._sets[which]
            if trajectory_id in s.n_rows:
                raise InvalidInput(f"trajectory {trajectory_id!r} is already in the {which} validation set")
            ids = np.arange(self._next_id, self._next_id + len(v), dtype=np.int64)
            self._next_id += len(v)
            s.index.add_with_ids(v, ids)
            self._ann_add(s, v, ids)
            s.rows.update({int(i): (trajectory_id, int(st)) for i, st in zip(ids, steps)})
            if norms is not None:
                s.norms.update(zip(ids.tolist(), norms.tolist()))
            s.mean_direction = None
            s.n_rows[trajectory_id] = len(ids)
        return ids

    def remove(self, trajectory_id: str, which: str = "positive") -> int:
        with self.lock.write():
            s = self._sets[which]
            ids = [i for i, (t, _) in s.rows.items() if t == trajectory_id]
            if not ids:
                raise NotFound(f"trajectory {trajectory_id!r} is not in the {which} validation set")
            s.index.remove_ids(np.asarray(ids, dtype=np.int64))
            self._ann_remove(s, ids)
            for i in ids:
                del s.rows[i]
                s.norms.pop(i, None)
            s.mean_direction = None
            del s.n_rows[trajectory_id]
        return len(ids)

    def _check(self, v: np.ndarray) -> np.ndarray:
        v = np.ascontiguousarray(v, dtype=np.float32)
        if v.ndim != 2 or v.shape[1] != self.dim:
            raise InvalidInput(f"vectors must be [N, {self.dim}], got {v.shape}")
        if not np.isfinite(v).all():
            raise InvalidInput("vectors contain NaN/Inf")
        return v

    # ---- persistence (indexer/snapshot.py) -------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write the snapshot to ``directory`` atomically, replacing a QoQ index there (never anything else)."""
        return snapshot.save(self, directory)

    @staticmethod
    def recover(directory: str | os.PathLike) -> bool:
        return snapshot.recover(directory)

    @staticmethod
    def read_meta(directory: str | os.PathLike) -> dict:
        """The ``meta`` an index was saved with (policy, checkpoint, obs_keys, ...), without loading its vectors."""
        return snapshot.read_meta(directory)

    @staticmethod
    def read_config_hash(directory: str | os.PathLike) -> str:
        return snapshot.read_config_hash(directory)

    @classmethod
    def load(cls, directory: str | os.PathLike, expect_hash: str | None = None, verify: bool = True) -> "ValidationIndex":
        return snapshot.load(cls, directory, expect_hash, verify)
