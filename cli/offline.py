"""Offline subcommands: ``qoq train``, ``qoq index build``, ``qoq rank``."""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path


def _keys(s: str | None) -> list[str] | None:
    return [k for k in s.split(",") if k] if s else None


def _proj(s: str) -> int | None:
    if s.lower() == "none":
        return None
    try:
        k = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--proj-dim must be an integer or 'none', got {s!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError("--proj-dim must be >= 1")
    return k


def register(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("train", help="train a built-in BC policy on a demo archive")
    t.add_argument("--archive", required=True, help="zarr store or robomimic .hdf5")
    t.add_argument("--policy", choices=["mlp", "transformer", "flow"], default="transformer")
    t.add_argument("--out", required=True, help="checkpoint file to write")
    t.add_argument("--obs-keys", type=_keys, help="robomimic low-dim obs keys, in order (hdf5 only)")
    t.add_argument("--steps", type=int, default=2000)
    t.add_argument("--batch-size", type=int, default=256)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--history", type=int, help="observation window (default: 8 for transformer, 1 otherwise)")
    t.add_argument("--width", type=int, help="hidden width / d_model (default 256)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--only-successes", action="store_true", help="train on trajectories labelled successful only")
    t.set_defaults(func=cmd_train)

    ix = sub.add_parser("index", help="validation index commands").add_subparsers(dest="index_cmd", required=True)
    b = ix.add_parser("build", help="build a validation index from good (and optionally failed) demos")
    b.add_argument("--policy", required=True, help="built-in name (mlp, transformer, flow) or package.module:factory")
    b.add_argument("--checkpoint", required=True)
    b.add_argument("--validation", required=True, help="archive of good demonstrations (positive set)")
    b.add_argument("--negative", help="archive of failed rollouts (negative set)")
    b.add_argument("--out", required=True, help="index directory to write")
    b.add_argument("--layers", nargs="+", help="glob patterns over named_parameters() (default: all but the input encoder)")
    b.add_argument("--proj-dim", type=_proj, default=8192, help="OPORP bins k, or 'none' for exact gradients (default 8192)")
    b.add_argument("--seed", type=int, default=0, help="OPORP seed")
    b.add_argument("--obs-keys", type=_keys)
    b.add_argument("--batch-size", type=int, default=64)
    b.set_defaults(func=cmd_index_build)

    r = sub.add_parser("rank", help="score and rank every trajectory of an archive")
    r.add_argument("--index", required=True)
    r.add_argument("--archive", required=True)
    r.add_argument("--out", required=True, help="CSV: trajectory_id,score,rank,n_pairs,selected")
    r.add_argument("--budget", type=int, help="trajectories to keep (default: #successes if labelled, else half)")
    r.add_argument("--aggregate", choices=["max", "mean"], default="max", help="max (QoQ) or mean influence")
    r.add_argument("--obs-keys", type=_keys)
    r.add_argument("--checkpoint", help="policy checkpoint, if it moved since the index was built")
    r.add_argument("--batch-size", type=int, default=64)
    r.set_defaults(func=cmd_rank)


def cmd_train(a: argparse.Namespace) -> int:
    from qoq.indexer.policies import build, save_checkpoint
    from qoq.indexer.storage import read_archive
    from qoq.indexer.train import TrainConfig, train_policy

    trajs = read_archive(a.archive, a.obs_keys)
    if a.only_successes:
        trajs = [t for t in trajs if t.success]
    kw: dict = {"obs_dim": trajs[0].obs.shape[1], "action_dim": trajs[0].action.shape[1]}
    if a.history:
        kw["history"] = a.history
    if a.width:
        kw["d_model" if a.policy == "transformer" else "hidden"] = a.width
    policy = build(a.policy, **kw)
    res = train_policy(policy, trajs, TrainConfig(steps=a.steps, batch_size=a.batch_size, lr=a.lr, seed=a.seed))
    save_checkpoint(policy, a.out, {"archive": str(a.archive), "steps": a.steps, "first_loss": res.first, "last_loss": res.last})
    print(f"trained {a.policy} on {len(trajs)} trajectories ({sum(len(t) for t in trajs)} pairs): "
          f"loss {res.first:.3f} -> {res.last:.3f}; wrote {a.out}")
    return 0


def cmd_index_build(a: argparse.Namespace) -> int:
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine
    from qoq.indexer.storage import read_archive

    eng = Engine.create(a.policy, a.checkpoint, a.layers, ProjectorConfig(a.proj_dim, a.seed), a.batch_size)
    n_pos = eng.add_validation(read_archive(a.validation, a.obs_keys), "positive", progress=True)
    n_neg = eng.add_validation(read_archive(a.negative, a.obs_keys), "negative", progress=True) if a.negative else 0
    eng.save(a.out)
    print(f"index {a.out}: {n_pos} positive / {n_neg} negative pairs, dim {eng.featurizer.dim}, "
          f"{eng.featurizer.n_params} gradient parameters, config {eng.config_hash}")
    return 0


def write_ranking_csv(path: str | Path, ranking) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["trajectory_id", "score", "rank", "n_pairs", "selected"])
        for r in ranking:
            w.writerow([r.trajectory_id, f"{r.score:.8f}", r.rank, r.n_pairs, int(r.selected)])
    tmp.replace(path)


def cmd_rank(a: argparse.Namespace) -> int:
    from qoq.indexer.engine import Engine
    from qoq.indexer.storage import read_archive

    eng = Engine.load(a.index, a.batch_size, checkpoint=a.checkpoint)
    trajs = read_archive(a.archive, a.obs_keys)
    ranking, _ = eng.rank(trajs, a.budget, a.aggregate, progress=True)
    write_ranking_csv(a.out, ranking)
    kept = [r for r in ranking if r.selected]
    labels = {t.trajectory_id: t.success for t in trajs}
    msg = f"ranked {len(ranking)} trajectories, kept {len(kept)}; wrote {a.out}"
    if kept and all(labels[r.trajectory_id] is not None for r in kept):
        msg += f"; {sum(bool(labels[r.trajectory_id]) for r in kept)}/{len(kept)} kept are labelled successes"
    print(msg, file=sys.stdout)
    return 0
