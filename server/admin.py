"""Batch re-ranking of a server-side archive and the server description (GetInfo): read-only
work on a :class:`~qoq.server.core.LiveScorer` that is not part of the live pair path."""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Iterator, Sequence

import numpy as np

from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput
from qoq.indexer.scoring import default_budget
from qoq.indexer.storage import obs_keys_for, read_archive
from qoq.indexer.trajectory import validate_archive

from .paths import confine

if TYPE_CHECKING:
    from .core import LiveScorer

CHUNK_BYTES = 64 << 20  # of vectors a RerankArchive chunk holds at most (beside the live store's)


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
    validate_archive(trajs, path, meta.get("obs_dim"), meta.get("action_dim"))  # (the error names the archive)
    if budget is not None and budget > len(trajs):  # (every one was kept, as qoq rank refuses)
        raise InvalidInput(f"budget {budget} is more than the {len(trajs)} trajectories of {path}: pass at most "
                           f"{len(trajs)}, or 0 for the default")
    if check_ids is not None:
        check_ids([t.trajectory_id for t in trajs])
    total = sum(len(t) for t in trajs)
    with scorer.pairs.lock:
        index = scorer.engine.index.copy()
    scores, done = [], 0
    yield "progress", (0, total, 0, len(trajs))
    # chunks of at most ``chunk`` trajectories and about CHUNK_BYTES of vectors, whichever is less: a request's
    # chunk_trajectories alone held a whole archive's vectors at once (4.3 GB for 360k pairs of 2244 floats
    # beside the live store, one call from any station: a review); each chunk is a progress update
    dim = scorer.engine.featurizer.dim
    for n_trajs, part in scorer.engine.score_chunks(trajs, chunk_trajectories=max(1, chunk), index=index,
                                                    chunk_pairs=max(256, CHUNK_BYTES // (4 * dim)),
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
    # (each set's ids and count from one read of it; not under the scorer's lock, which a validation change holds
    #  while it rescores the store: GetInfo answers meanwhile)
    pos_ids, neg_ids = index.trajectories("positive"), index.trajectories("negative")
    return {"config_hash": eng.config_hash, "policy": eng.policy_spec, "layers": list(cfg.layers),
            "proj_dim": cfg.projector.proj_dim or 0, "dim": eng.featurizer.dim, "obs_dim": scorer.obs_dim or 0,
            "action_dim": scorer.action_dim or 0, "history": eng.history, "checkpoint": eng.checkpoint,
            "n_positive_vectors": index.size("positive"), "n_negative_vectors": index.size("negative"),
            "n_positive_trajectories": len(pos_ids), "n_negative_trajectories": len(neg_ids),
            "budget": scorer.budget if scorer.budget is not None else default_budget(counts["n_trajectories"]),
            "obs_keys": list(index.meta.get("obs_keys") or ()), "obs_keys_default": index.meta.get("obs_keys_default") or "",
            "index_search": index.index_config.describe(), "max_queue": scorer.max_queue,
            "max_batch": scorer.max_batch, "positive_ids": pos_ids, "negative_ids": neg_ids, **counts}
