"""Batch re-ranking of a server-side archive and the server description (GetInfo): read-only
work on a :class:`~qoq.server.core.LiveScorer` that is not part of the live pair path."""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

from qoq.indexer.engine import Engine
from qoq.indexer.scoring import default_budget
from qoq.indexer.storage import obs_keys_for, read_archive

from .paths import confine

if TYPE_CHECKING:
    from .core import LiveScorer


def rerank(scorer: "LiveScorer", path: str, obs_keys: Sequence[str] | None = None, budget: int | None = None,
           chunk: int = 16, check_ids: Callable[[Sequence[str]], None] | None = None) -> Iterator[tuple[str, object]]:
    """Yield ``("progress", (done_pairs, total_pairs, done_trajs, total_trajs))`` then
    ``("result", (ranking, budget, n_pairs))`` -- the ranking of ``Engine.rank`` (up to the float32 noise of
    other featurizer batches: chunks cut them elsewhere) under the
    validation sets as they were when the job started (validation updates during it do not reach it:
    a ranking never mixes two states of the index).
    ``path`` must lie under the scorer's ``archive_roots`` (:func:`qoq.server.paths.confine`);
    ``check_ids`` may refuse the archive's trajectory ids before any scoring."""
    real = confine(path, scorer.archive_roots)
    meta = scorer.engine.index.meta
    keys = obs_keys_for(obs_keys, meta.get("obs_keys"), "the server's index", meta.get("obs_keys_default"), real)
    trajs = read_archive(real, keys)
    if check_ids is not None:
        check_ids([t.trajectory_id for t in trajs])
    total = sum(len(t) for t in trajs)
    with scorer.pairs.lock:
        index = scorer.engine.index.copy()
    scores, done = [], 0
    yield "progress", (0, total, 0, len(trajs))
    for n_trajs, part in scorer.engine.score_chunks(trajs, chunk_trajectories=max(1, chunk), index=index,
                                                    featurize_lock=scorer.featurize_lock):
        scores.append(part["max"])
        done += len(part["max"])
        yield "progress", (done, total, n_trajs, len(trajs))
    if budget is None:
        budget = default_budget(len(trajs), [t.success for t in trajs])
    yield "result", (Engine.ranking(trajs, np.concatenate(scores), budget), budget, total)


def info(scorer: "LiveScorer") -> dict:
    eng, index = scorer.engine, scorer.engine.index
    counts = scorer.pairs.counts()
    cfg = eng.featurizer.config
    return {"config_hash": eng.config_hash, "policy": eng.policy_spec, "layers": list(cfg.layers),
            "proj_dim": cfg.projector.proj_dim or 0, "dim": eng.featurizer.dim, "obs_dim": scorer.obs_dim or 0,
            "action_dim": scorer.action_dim or 0, "history": eng.history, "checkpoint": eng.checkpoint,
            "n_positive_vectors": index.size("positive"), "n_negative_vectors": index.size("negative"),
            "n_positive_trajectories": index.n_trajectories("positive"),
            "n_negative_trajectories": index.n_trajectories("negative"),
            "budget": scorer.budget if scorer.budget is not None else default_budget(counts["n_trajectories"]),
            "obs_keys": list(index.meta.get("obs_keys") or ()), "obs_keys_default": index.meta.get("obs_keys_default") or "",
            **counts}
