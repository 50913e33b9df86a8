"""The engine: a policy, its featurizer and a validation index, loaded together and kept
consistent by the config hash. The CLI, the gRPC server, the batch re-ranker and the evaluation
harness all score through this class."""
from __future__ import annotations

import logging
import os
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from .config import FeaturizerConfig, ProjectorConfig, digest_mismatch, file_digest, folder_files
from .errors import ConfigMismatch, InvalidInput
from .featurize import Featurizer, select_parameters
from .history import windows
from .index import SETS, ValidationIndex, check_validation_vectors
from .policies.registry import code_changes, code_digest, load_policy
from .scoring import (Aggregate, TrajectoryScore, check_aggregate, default_budget, pair_scores, rank_trajectories,
                      split_by_trajectory, trajectory_means)
from .snapshot import beside_index, recorded_checkpoint
from .trajectory import Trajectory, validate_all
from .values import LARGE, peak

log = logging.getLogger(__name__)


@dataclass
class Featurized:
    """Unit gradient vectors of a list of trajectories, concatenated in order, and the norms of the
    (projected) raw gradients they are the directions of."""

    ids: list[str]
    lengths: list[int]
    vectors: np.ndarray
    norms: np.ndarray

    def split(self, rows: np.ndarray | None = None) -> list[np.ndarray]:
        """``rows`` (default: the vectors; e.g. the norms) cut into the trajectories' parts."""
        return split_by_trajectory(self.vectors if rows is None else rows, self.lengths)

    def zero_gradients(self) -> dict[str, int]:
        """Trajectory id -> its pairs whose gradient w.r.t. the chosen layers is zero (they score 0)."""
        if not (self.norms == 0).any():
            return {}
        return {t: k for t, n in zip(self.ids, self.split(self.norms)) if (k := int((n == 0).sum()))}


def warn_zero_gradients(zero: dict[str, int]) -> None:
    """Say which pairs scored 0 whatever they hold, rather than rank them without a word."""
    if zero:
        some = ", ".join(f"{t} ({k})" for t, k in list(zero.items())[:5]) + (", ..." if len(zero) > 5 else "")
        log.warning("%d pairs of %d trajectories have a zero gradient w.r.t. the chosen layers, so they score "
                    "0 whatever they hold: %s (other layers would see them)", sum(zero.values()), len(zero), some)


class Engine:
    def __init__(self, featurizer: Featurizer, index: ValidationIndex, policy_spec: str, checkpoint: str) -> None:
        if index.config_hash != featurizer.config_hash:
            raise ConfigMismatch(f"index config hash {index.config_hash} != featurizer {featurizer.config_hash}")
        self.featurizer = featurizer
        self.index = index
        self.policy_spec = policy_spec
        self.checkpoint = checkpoint

    @classmethod
    def create(cls, policy_spec: str, checkpoint: str | os.PathLike, layers: Sequence[str] | None = None,
               projector: ProjectorConfig = ProjectorConfig(), batch_size: int = 64, device: str | None = None,
               k_over_d_ok: bool = False) -> "Engine":
        """``k_over_d_ok``: a k over the chosen layers' gradient size is meant (an ablation over layers at one k),
        not warned about."""
        checkpoint = str(Path(checkpoint).resolve())
        policy = load_policy(policy_spec, checkpoint)
        if layers:
            select_parameters(policy, layers, every=True)  # (each typed pattern must match a parameter)
        feat = Featurizer(policy, layers, projector, checkpoint_digest=file_digest(checkpoint), policy_name=policy_spec,
                          batch_size=batch_size, device=device, copy_policy=False)
        if policy_spec.startswith("__main__:"):  # (its index loaded here, and nowhere else: a library walkthrough)
            log.warning("policy factory %r lives in this script or notebook (__main__): qoq rank, qoq serve and Ray "
                        "workers cannot load an index built with it; put the factory in a module (pkg.mod:factory)",
                        policy_spec)
        k = projector.proj_dim
        if k is not None and k > feat.n_params and not k_over_d_ok:  # (qoq index build refuses it, or goes exact)
            log.warning("proj_dim %d exceeds the %d gradient parameters of the chosen layers: bins past %d stay empty "
                        "(the same scores as exact, a larger index); ProjectorConfig(None) keeps the exact gradients, "
                        "as qoq index build does by default", k, feat.n_params, feat.n_params)
        return cls._empty(feat, policy_spec, checkpoint)

    @classmethod
    def _empty(cls, feat: Featurizer, policy_spec: str, checkpoint: str) -> "Engine":
        policy = feat.policy
        meta = {"policy": policy_spec, "checkpoint": checkpoint, "checkpoint_files": folder_files(checkpoint),
                "featurizer": feat.config.to_dict(),
                "obs_dim": getattr(policy, "obs_dim", None), "action_dim": getattr(policy, "action_dim", None),
                "history": feat.history, "n_params": feat.n_params, "policy_code": code_digest(policy_spec, policy),
                "projection_digest": feat.projector.digest() if feat.projector is not None else "",
                "torch": torch.__version__}
        return cls(feat, ValidationIndex(feat.dim, feat.config_hash, meta), policy_spec, checkpoint)

    def with_projector(self, projector: ProjectorConfig) -> "Engine":
        """The same policy and layers with another projector, an empty index (the policy's factory is not
        called again: ``qoq index build`` ran a slow or printing factory twice)."""
        f = self.featurizer
        feat = Featurizer(f.policy, f.config.layers, projector, checkpoint_digest=f.config.checkpoint_digest,
                          policy_name=self.policy_spec, batch_size=f.batch_size, device=f.device, copy_policy=False)
        return self._empty(feat, self.policy_spec, self.checkpoint)

    @classmethod
    def load(cls, index_dir: str | os.PathLike, batch_size: int = 64, device: str | None = None,
             checkpoint: str | None = None, verify: bool = True) -> "Engine":
        """Reopen a saved index with its policy. The checkpoint must still hash to the recorded digest.
        ``verify=False`` skips the index files' checksums (see :func:`qoq.indexer.snapshot.load`)."""
        index = ValidationIndex.load(index_dir, verify=verify)
        meta = index.meta
        cfg = FeaturizerConfig.from_dict(meta["featurizer"])
        ckpt = checkpoint or recorded_checkpoint(index_dir, meta, say=True)
        if not Path(ckpt).exists():
            raise InvalidInput(f"checkpoint {ckpt}: no such file" if checkpoint else
                               f"{index_dir}: its policy checkpoint {ckpt} is missing{beside_index(index_dir, meta, ckpt)} "
                               "(pass --checkpoint)")
        if file_digest(ckpt) != cfg.checkpoint_digest:
            raise ConfigMismatch(f"checkpoint {ckpt} does not match the index {index_dir} (digest differs: "
                                 f"{digest_mismatch(ckpt, meta.get('checkpoint_files'))})"
                                 f"{'' if checkpoint else beside_index(index_dir, meta, ckpt, missing=False)}")
        policy = load_policy(meta["policy"], ckpt)
        changed = code_changes(meta.get("policy_code", {}), code_digest(meta["policy"], policy))
        if changed:  # (a warning, not a refusal: most edits change no gradient, and the index's vectors stay valid
            #          for the code they were made with)
            log.warning("%s: the source of policy %s is not what it was when the index was built: %s. The config "
                        "hash covers checkpoint, layers and projector, not code: if the loss or the model changed, "
                        "new gradients do not compare with the index's (rebuild it)",
                        index_dir, meta["policy"], ", ".join(changed))
        feat = Featurizer(policy, cfg.layers, cfg.projector, cfg.checkpoint_digest, meta["policy"], batch_size, device,
                          copy_policy=False)
        if feat.config_hash != index.config_hash:
            raise ConfigMismatch(f"{index_dir}: the policy loaded from {meta['policy']} with {ckpt} does not give the "
                                 f"index's configuration (hash {feat.config_hash} != {index.config_hash})")
        drawn = feat.projector.digest() if feat.projector is not None else ""
        if meta.get("projection_digest") and drawn != meta["projection_digest"]:  # (indexes before: not recorded)
            built = meta.get("torch", "?")
            why = (f"this torch {torch.__version__} draws another OPORP projection from seed {cfg.projector.seed} than "
                   f"the torch {built} that built the index" if built != torch.__version__ else
                   f"the OPORP projection drawn from seed {cfg.projector.seed} differs from the one the index was built "
                   f"with, under the same torch {built} (its manifest edited, or another build of torch)")
            fix = f"use torch {built} or rebuild the index" if built != torch.__version__ else "rebuild the index"
            raise ConfigMismatch(f"{index_dir}: {why} (projection {drawn} != {meta['projection_digest']}): its vectors "
                                 f"would not compare with new ones; {fix}")
        meta["checkpoint"] = str(Path(ckpt).resolve())  # (where it is now, digest checked: a later save records it)
        return cls(feat, index, meta["policy"], str(ckpt))

    # ---- shapes --------------------------------------------------------------------------
    @property
    def obs_dim(self) -> int | None:
        return self.index.meta.get("obs_dim")

    @property
    def action_dim(self) -> int | None:
        return self.index.meta.get("action_dim")

    @property
    def history(self) -> int:
        return self.featurizer.history

    @property
    def config_hash(self) -> str:
        return self.featurizer.config_hash

    # ---- featurizing and scoring -----------------------------------------------------------
    def featurize(self, trajectories: Sequence[Trajectory], progress: bool = False, desc: str = "gradients",
                  on_batch: Callable[[int], object] | None = None) -> Featurized:
        trajectories = list(trajectories)
        validate_all(trajectories, self.obs_dim, self.action_dim)
        obs = np.concatenate([windows(t.obs, self.history, t.context) for t in trajectories])
        act = np.concatenate([t.action for t in trajectories])
        vecs, norms = self.featurizer.featurize_with_norms(obs, act, progress=progress, desc=desc, on_batch=on_batch)
        f = Featurized([t.trajectory_id for t in trajectories], [len(t) for t in trajectories], vecs, norms)
        if not np.isfinite(vecs).all():  # name them: a whole archive's ranking would fail on one
            bad = [tid for tid, v in zip(f.ids, f.split()) if not np.isfinite(v).all()]
            rows = ~np.isfinite(vecs).all(axis=1)
            top = peak(obs[rows], act[rows])
            losses = self.featurizer.losses(obs[rows], act[rows]) if top < LARGE else None
            if losses is not None and not np.isfinite(losses).all():  # (it blamed the data: values under 5)
                raise InvalidInput(f"{type(self.featurizer.policy).__name__}.per_sample_loss is NaN/Inf on "
                                   f"{int((~np.isfinite(losses)).sum())} pairs of {bad} whose obs/action values are "
                                   f"finite, at most {top:.3g} in size: the policy's loss, not the data")
            raise InvalidInput(f"gradients of {bad} are not finite (obs/action values too large for float32?)")
        return f

    def featurize_windows(self, obs_windows: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.featurizer.featurize(obs_windows, actions)

    def warm_up(self) -> bool:
        """Featurize two made-up pairs so that the first real call does not pay the one-off costs
        (the grad-sampler's check against vmap, which imports torch's tracing machinery: about a
        second). False when the index does not record the pair shapes."""
        if not (self.obs_dim and self.action_dim):
            return False
        rng = np.random.default_rng(0)
        self.featurize_windows(rng.standard_normal((2, self.history, self.obs_dim), dtype=np.float32),
                               rng.standard_normal((2, self.action_dim), dtype=np.float32))
        return True

    def add_validation(self, trajectories: Sequence[Trajectory], which: str = "positive", progress: bool = False) -> int:
        """All or nothing: an id already in the set (or twice in ``trajectories``) adds none of them."""
        if which not in SETS:
            raise InvalidInput(f"validation set must be one of {SETS}, got {which!r}")
        present, seen = set(self.index.trajectories(which)), set()
        for t in trajectories:
            if t.trajectory_id in present or t.trajectory_id in seen:
                raise InvalidInput(f"trajectory {t.trajectory_id!r} is already in the {which} validation set"
                                   + ("" if t.trajectory_id in present else " (given twice)") + ": nothing was added")
            seen.add(t.trajectory_id)
        f = self.featurize(trajectories, progress, desc=f"{which} validation")  # (refuses non-finite ones)
        parts = f.split()
        for tid, vecs in zip(f.ids, parts):
            check_validation_vectors(vecs, tid)  # all before any is added
        for tid, vecs, norms in zip(f.ids, parts, f.split(f.norms)):
            self.index.add(vecs, tid, which=which, norms=norms)
        if trajectories and self.obs_dim is None:  # a policy without obs_dim/action_dim: the validation set's
            self.index.meta["obs_dim"] = int(trajectories[0].obs.shape[1])  # (later archives are checked against them)
        if trajectories and self.action_dim is None:
            self.index.meta["action_dim"] = int(trajectories[0].action.shape[1])
        return len(f.vectors)

    def score_vectors(self, vectors: np.ndarray, aggregate: Aggregate = "max") -> np.ndarray:
        return pair_scores(self.index, vectors, aggregate)

    def score(self, trajectories: Sequence[Trajectory], aggregates: Sequence[Aggregate] = ("max",),
              progress: bool = False, chunk_pairs: int | None = None) -> dict[str, np.ndarray]:
        """Pair scores of every pair of ``trajectories`` (concatenated), for each aggregate.

        Features are computed chunk by chunk (about ``chunk_pairs`` pairs at a time; by default as
        many as fit in ~512 MB of vectors), so memory stays bounded whatever the archive size or
        projection dimension -- exact (unprojected) scoring included."""
        trajectories = list(trajectories)
        out: dict[str, list[np.ndarray]] = {a: [] for a in aggregates}
        bar = None
        on_batch = lambda n: bar.update(n) if bar is not None else None  # noqa: E731
        chunks = self.score_chunks(trajectories, aggregates, chunk_pairs=chunk_pairs, on_batch=on_batch)  # (checks)
        if progress:  # (after the checks: a refusal printed a bar at 0 %)
            from tqdm import tqdm

            bar = tqdm(total=sum(len(t) for t in trajectories), desc="scoring", unit="pair")
        for _, part in chunks:  # (the bar moves per featurizer batch: a chunk can be the whole archive)
            for a, v in part.items():
                out[a].append(v)
        if bar is not None:
            bar.close()
        return {a: np.concatenate(v) for a, v in out.items()}

    def score_chunks(self, trajectories: Sequence[Trajectory], aggregates: Sequence[Aggregate] = ("max",),
                     chunk_pairs: int | None = None, chunk_trajectories: int | None = None,
                     index: ValidationIndex | None = None, featurize_lock: AbstractContextManager | None = None,
                     on_batch: Callable[[int], object] | None = None, zero_gradients: dict[str, int] | None = None,
                     ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """Score ``trajectories`` a chunk at a time: yields ``(trajectories done, {aggregate: the chunk's
        pair scores})``. A chunk closes at the trajectory that takes it to ``chunk_pairs`` pairs (see
        :meth:`score`; a trajectory is never split), or at ``chunk_trajectories`` trajectories when that is given. ``index``: score against it instead of ``self.index`` (a copy, so that a
        live server's validation updates do not reach a job under way); ``featurize_lock`` is held
        while each chunk is featurized (a shared featurizer). Zero-gradient pairs are warned about once
        the last chunk is scored -- or, given ``zero_gradients``, put in it (id -> pairs) for the caller to tell.
        Bad input is refused by this call, before the first chunk is asked for."""
        trajectories = list(trajectories)
        for a in aggregates:  # (a typo was refused after the first chunk's featurizing)
            check_aggregate(a)
        validate_all(trajectories, self.obs_dim, self.action_dim)  # (all of them before any work)
        return self._score_chunks(trajectories, aggregates, chunk_pairs, chunk_trajectories, index, featurize_lock,
                                  on_batch, zero_gradients)

    def _score_chunks(self, trajectories: list[Trajectory], aggregates: Sequence[Aggregate], chunk_pairs: int | None,
                      chunk_trajectories: int | None, index: ValidationIndex | None,
                      featurize_lock: AbstractContextManager | None, on_batch: Callable[[int], object] | None,
                      zero_out: dict[str, int] | None = None) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        if chunk_pairs is None:
            chunk_pairs = max(256, (512 << 20) // (4 * self.featurizer.dim))
        chunks, cur, n = [], [], 0
        for t in trajectories:
            cur.append(t)
            n += len(t)
            if n >= chunk_pairs or (chunk_trajectories and len(cur) >= chunk_trajectories):
                chunks.append(cur)
                cur, n = [], 0
        if cur:
            chunks.append(cur)
        index = self.index if index is None else index
        zero: dict[str, int] = {} if zero_out is None else zero_out  # id -> its pairs with no gradient
        done = 0
        for chunk in chunks:
            with featurize_lock if featurize_lock is not None else nullcontext():
                f = self.featurize(chunk, on_batch=on_batch)
            zero.update(f.zero_gradients())
            done += len(chunk)
            yield done, {a: pair_scores(index, f.vectors, a) for a in aggregates}
        if zero_out is None:
            warn_zero_gradients(zero)

    def rank(self, trajectories: Sequence[Trajectory], budget: int | None = None, aggregate: Aggregate = "max",
             progress: bool = False) -> tuple[list[TrajectoryScore], np.ndarray]:
        """Score and rank an archive. Returns the ranking and the pair scores (concatenated)."""
        trajectories = list(trajectories)
        scores = self.score(trajectories, (aggregate,), progress)[aggregate]
        return self.ranking(trajectories, scores, budget), scores

    @staticmethod
    def ranking(trajectories: Sequence[Trajectory], scores: np.ndarray, budget: int | None = None) -> list[TrajectoryScore]:
        if budget is None:
            budget = default_budget(len(trajectories), [t.success for t in trajectories])
        means = trajectory_means([t.trajectory_id for t in trajectories], [len(t) for t in trajectories], scores)
        return rank_trajectories(means, budget)

    def save(self, index_dir: str | os.PathLike) -> Path:
        return self.index.save(index_dir)
