"""Offline subcommands: ``qoq train``, ``qoq index build``, ``qoq rank``, ``qoq import``."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .argtypes import (K_UNSET, nonneg_int, obs_keys, positive_float, positive_int, proj_dim, resolve_k, seed,
                       small_k_note)
from .outputs import check_output, file_out, holds_files, note, store_summary


OBS_KEYS_HELP = ("observation keys, comma-separated, concatenated in order: robomimic obs/<key>, ReplayBuffer "
                 "data/<key>, LeRobot columns (default: all low-dim / data/obs / observation.state)")


def _recorded_keys_help(what: str) -> str:
    return ("observation keys, comma-separated, concatenated in order (default: the keys " + what + " records, else "
            "all low-dim / data/obs / observation.state; other keys, or the same in another order, are refused)")
FILTER_HELP = "robomimic mask/<key> or LeRobot info.json split to read (e.g. train, valid)"


def register(sub: argparse._SubParsersAction) -> None:
    t = sub.add_parser("train", help="train a built-in BC policy on a demo archive")
    t.add_argument("--archive", required=True, help="archive to train on: zarr store, robomimic .hdf5, ReplayBuffer "
                   "zarr or LeRobot folder")
    t.add_argument("--policy", choices=["mlp", "transformer", "flow"], default="transformer",
                   help="built-in policy: MLP Gaussian, the paper's transformer, or a flow-matching policy")
    t.add_argument("--out", required=True, help="checkpoint file to write (a new file, or a checkpoint qoq train wrote)")
    t.add_argument("--obs-keys", type=obs_keys, help=OBS_KEYS_HELP)
    t.add_argument("--filter-key", help=FILTER_HELP)
    t.add_argument("--steps", type=positive_int, default=2000, help="optimiser steps")
    t.add_argument("--batch-size", type=positive_int, default=256, help="state-action pairs per step")
    t.add_argument("--lr", type=positive_float, default=1e-3, help="Adam learning rate")
    t.add_argument("--history", type=positive_int, help="observation window (default: 8 for transformer, 1 otherwise)")
    t.add_argument("--width", type=positive_int,
                   help="hidden width / d_model (default 256; a transformer's feed-forward layers are 4 x as wide)")
    t.add_argument("--seed", type=seed, default=0, help="seed of the initial weights and the batches")
    t.add_argument("--only-successes", action="store_true", help="train on trajectories labelled successful only")
    t.set_defaults(func=cmd_train)

    ix = sub.add_parser("index", help="validation index commands").add_subparsers(dest="index_cmd", required=True)
    b = ix.add_parser("build", help="build a validation index from good (and optionally failed) demos")
    b.add_argument("--policy", required=True, help="built-in name (mlp, transformer, flow) or package.module:factory")
    b.add_argument("--checkpoint", required=True, help="the policy's checkpoint (qoq train's, or your factory's)")
    b.add_argument("--validation", required=True, help="archive of good demonstrations (positive set)")
    b.add_argument("--negative", help="archive of failed rollouts (negative set)")
    b.add_argument("--out", required=True, help="index directory to write")
    b.add_argument("--layers", nargs="+", action="extend", help="glob patterns over named_parameters() (default: the policy's own "
                   "choice -- the transformer's blocks.*, ln_f.*, head.*; else all but the input encoder, names "
                   "starting with encoder., obs_encoder. or vision, and frozen (requires_grad=False) parameters)")
    b.add_argument("--proj-dim", type=proj_dim, default=K_UNSET,
                   help="OPORP bins k, or 'none' for exact gradients (default 8192, or exact when the chosen layers hold "
                        "at most 8192 gradient parameters; refused above the gradient size)")
    b.add_argument("--seed", type=seed, default=0, help="OPORP seed")
    b.add_argument("--obs-keys", type=obs_keys, help=_recorded_keys_help("qoq train's checkpoint"))
    b.add_argument("--filter-key", help="split of --validation to use (" + FILTER_HELP + ")")
    b.add_argument("--negative-filter-key", help="split of --negative to use")
    b.add_argument("--batch-size", type=positive_int, default=64, help="pairs per gradient batch")
    b.add_argument("--index-type", choices=["flat", "ivf", "hnsw"], default="flat",
                   help="validation search: exact flat (default), IVF or HNSW (approximate, for large sets)")
    b.add_argument("--nlist", type=positive_int, help="IVF lists (--index-type ivf; default 1024, capped at #vectors/39)")
    b.add_argument("--nprobe", type=positive_int, help="IVF lists searched per query (--index-type ivf; default 32)")
    b.add_argument("--hnsw-m", type=positive_int, help="HNSW graph degree M (--index-type hnsw; default 32)")
    b.add_argument("--ef-search", type=positive_int, help="HNSW search breadth (--index-type hnsw; default 128)")
    b.set_defaults(func=cmd_index_build)
    from . import index_info

    index_info.register(ix)

    r = sub.add_parser("rank", help="score and rank every trajectory of an archive")
    r.add_argument("--index", required=True, help="index directory (qoq index build)")
    r.add_argument("--archive", required=True, help="archive to rank: zarr store, robomimic .hdf5, ReplayBuffer zarr "
                   "or LeRobot folder")
    r.add_argument("--out", help="CSV: trajectory_id,score,rank,n_pairs,selected (a .parquet path: the same table "
                   "as parquet)")
    r.add_argument("--write-back", action="store_true", help="also write scores next to the source archive "
                   "(LeRobot: meta/qoq_scores.parquet; others: <file name>.qoq_scores.csv beside it, "
                   "e.g. demo.hdf5.qoq_scores.csv; a --filter-key K split: qoq_scores.K.parquet / "
                   ".qoq_scores.K.csv, a K with characters a file name should not hold getting a digest of K)")
    r.add_argument("--scores-out", help="write the source-keyed scores here instead (.csv or .parquet)")
    r.add_argument("--plot", metavar="FILE.png", help="also draw the ranking: scores by rank with the budget's cut, "
                   "their histogram (by label when the archive has labels) and the per-step scores of the 3 best and "
                   "3 worst trajectories (.png, .pdf or .svg)")
    r.add_argument("--filter-key-out", metavar="KEY", help="robomimic hdf5 archive: also write the kept demos into "
                   "it as filter key mask/KEY, which robomimic trains on with train.hdf5_filter_key=KEY (a key "
                   "QoQ wrote is replaced; the dataset's own splits and the --filter-key being ranked are refused)")
    r.add_argument("--filter-key", help=FILTER_HELP)
    r.add_argument("--budget", type=nonneg_int, help="trajectories to keep (default: #successes when every trajectory is labelled, else half; at least 1)")
    r.add_argument("--aggregate", choices=["max", "mean"], default="max", help="max (QoQ) or mean: the averaged influence of the paper's eq. 4 / Sec. IV Step 1 (the ablation baseline)")
    r.add_argument("--obs-keys", type=obs_keys, help=_recorded_keys_help("the index"))
    r.add_argument("--checkpoint", help="policy checkpoint, if it moved since the index was built")
    r.add_argument("--batch-size", type=positive_int, default=64, help="pairs per gradient batch")
    r.add_argument("--engine", choices=["local", "ray"], default="local",
                   help="local: this process; ray: Ray Data actors (pip install -e '.[ray]' in the QoQ checkout)")
    r.add_argument("--num-workers", type=positive_int, help="Ray featurizer actors (--engine ray; default 2)")
    r.add_argument("--block-size", type=positive_int, help="trajectories per Ray block (--engine ray; default 16)")
    r.set_defaults(func=cmd_rank)

    im = sub.add_parser("import", help="convert a robomimic / ReplayBuffer / LeRobot archive into QoQ's zarr store")
    im.add_argument("src", help="robomimic .hdf5, ReplayBuffer zarr, or LeRobot folder (meta/info.json)")
    im.add_argument("dst", help="zarr store to write: new, an empty folder, or a store QoQ wrote (replaced)")
    im.add_argument("--format", default="auto", choices=["auto", "robomimic", "replay_buffer", "lerobot"],
                    help="the source's format (auto: from the path)")
    im.add_argument("--obs-keys", type=obs_keys, help=OBS_KEYS_HELP)
    im.add_argument("--filter-key", help=FILTER_HELP)
    im.set_defaults(func=cmd_import)


DEFAULT_K = 8192


def cmd_train(a: argparse.Namespace) -> int:
    from qoq.indexer.formats import default_obs_format, obs_keys_used
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.policies import build, is_checkpoint, save_checkpoint
    from qoq.indexer.storage import read_archive
    from qoq.indexer.train import TrainConfig, train_policy

    file_out([a.out], archives=[a.archive])
    if Path(a.out).exists() and not is_checkpoint(a.out):  # (any file was replaced, e.g. --out notes.txt)
        raise InvalidInput(f"{a.out} exists and is not a checkpoint qoq train wrote: choose another --out "
                           "(an existing QoQ checkpoint is replaced)")
    if Path(a.out).exists():  # (replaced without a word: an index built from it then refused the new one)
        note(f"--out {a.out} is an earlier checkpoint: this training will replace it (an index built from it will "
              "then refuse the new one: build it again)")
    trajs = read_archive(a.archive, a.obs_keys, a.filter_key)
    if a.only_successes:
        trajs = [t for t in trajs if t.success]
        if not trajs:
            raise InvalidInput(f"{a.archive}: no trajectory is labelled successful (--only-successes)")
    kw: dict = {"obs_dim": trajs[0].obs.shape[1], "action_dim": trajs[0].action.shape[1]}
    if a.history:
        kw["history"] = a.history
    if a.width:
        kw["d_model" if a.policy == "transformer" else "hidden"] = a.width
    policy = build(a.policy, seed=a.seed, **kw)
    res = train_policy(policy, trajs, TrainConfig(steps=a.steps, batch_size=a.batch_size, lr=a.lr, seed=a.seed))
    keys = obs_keys_used(a.archive, a.obs_keys, filter_key=a.filter_key)
    save_checkpoint(policy, a.out, {"archive": str(a.archive), "steps": a.steps, "first_loss": res.first,
                                    "last_loss": res.last, "obs_keys": keys,
                                    "obs_keys_default": default_obs_format(a.archive, keys)})
    print(f"trained {a.policy} on {len(trajs)} trajectories ({sum(len(t) for t in trajs)} pairs): "
          f"loss {res.first:.3f} -> {res.last:.3f}; wrote {a.out}")
    return 0


def _check_negative_is_not_positive(positive: list, negative: list, name: str) -> None:
    """A negative set that holds the validation demos (a copy of the store: the path check passed it) cancels
    every pair's maxes: refused when the two sets hold the same demos, noted when some are in both."""
    import hashlib

    from qoq.indexer.errors import InvalidInput

    def key(t) -> bytes:
        return hashlib.sha256(t.obs.tobytes() + b"|" + t.action.tobytes()).digest()
    pos, neg = {key(t) for t in positive}, [key(t) for t in negative]
    same = sum(k in pos for k in neg)
    if set(neg) == pos:  # (a subset does not cancel: each side is weighted by its set's size)
        raise InvalidInput(f"--negative {name} holds the demos of the --validation set (the same observations and "
                           "actions): every pair's positive and negative maxes would cancel (all scores 0); give the "
                           "failed rollouts")
    if same:
        note(f"{same} of the {len(negative)} demos of --negative {name} are also --validation demos: pairs near "
              "them get a positive and a negative max of about 1, which largely cancel")


def cmd_index_build(a: argparse.Namespace) -> int:
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.formats import default_obs_format, obs_keys_used
    from qoq.indexer.index import IndexConfig, check_replaceable
    from qoq.indexer.policies import checkpoint_extra
    from qoq.indexer.storage import obs_keys_for, read_archive
    from qoq.indexer.trajectory import validate_archive

    check_output(a.out, check_replaceable, a.checkpoint, a.validation, a.negative)
    from qoq.server.storedir import inside_a_store

    store = inside_a_store(Path(a.out))
    if store is not None:  # (STORE/index replaced the store's own snapshot: its set was served, rescored)
        raise InvalidInput(f"{a.out} is inside the pair store {store}: a store keeps the validation set its scores "
                           "were computed with (change it with AddValidation / RemoveValidation); choose another --out")
    if a.negative_filter_key and not a.negative:  # (it was ignored without a word)
        raise InvalidInput("--negative-filter-key picks a split of --negative: it needs --negative")
    if a.negative and Path(a.negative).resolve() == Path(a.validation).resolve() and a.negative_filter_key == a.filter_key:
        raise InvalidInput(f"--negative {a.negative} is the --validation set itself: every pair's positive and negative "
                           "maxes would cancel (all scores 0); give the failed rollouts, or another split with "
                           "--negative-filter-key")
    if holds_files(a.out):  # (replaced without a word)
        note(f"--out {a.out} is an earlier index: this build will replace it (a pair store a server wrote with it "
              "takes only an index of the same settings: build into a new folder to keep serving that store)")
    extra = checkpoint_extra(a.checkpoint)
    keys = obs_keys_for(a.obs_keys, extra.get("obs_keys"), f"checkpoint {a.checkpoint}", extra.get("obs_keys_default"),
                        a.validation)
    tuning = {"nlist": ("ivf", a.nlist), "nprobe": ("ivf", a.nprobe), "hnsw_m": ("hnsw", a.hnsw_m),
              "ef_search": ("hnsw", a.ef_search)}
    for name, (kind, value) in tuning.items():
        if value is not None and a.index_type != kind:  # (it was ignored without a word)
            raise InvalidInput(f"--{name.replace('_', '-')} tunes an {kind.upper()} index: it needs --index-type {kind}")
    cfg = IndexConfig(kind=a.index_type, **{k: v for k, (_, v) in tuning.items() if v is not None})
    eng = Engine.create(a.policy, a.checkpoint, a.layers, ProjectorConfig(None, a.seed), a.batch_size)  # (d first)
    d = eng.featurizer.n_params
    if (k := resolve_k(a.proj_dim, DEFAULT_K, d)) is not None:  # (None: OPORP would not compress)
        eng = eng.with_projector(ProjectorConfig(k, a.seed))
    if k_note := small_k_note(k):
        print(k_note, file=sys.stderr)
    eng.index.set_index_config(cfg)
    positive = read_archive(a.validation, keys, a.filter_key)
    keys = obs_keys_used(a.validation, keys, filter_key=a.filter_key)  # (a default robomimic read: the keys it took)
    negative = read_archive(a.negative, keys, a.negative_filter_key) if a.negative else []  # (before any featurizing)
    validate_archive(positive, a.validation, eng.obs_dim, eng.action_dim)  # (dims: was found after the positive set)
    if negative:
        validate_archive(negative, a.negative, positive[0].obs.shape[1], positive[0].action.shape[1])
        _check_negative_is_not_positive(positive, negative, a.negative)
    n_pos = eng.add_validation(positive, "positive", progress=True)
    eng.index.meta["obs_keys"] = keys  # qoq rank reads archives with these unless told otherwise
    eng.index.meta["obs_keys_default"] = default_obs_format(a.validation, keys)
    n_neg = eng.add_validation(negative, "negative", progress=True) if negative else 0
    eng.index.rebuild()
    eng.save(a.out)
    if k and k == d:
        print(f"note: k={k} equals the {d} gradient parameters, so OPORP does not compress them here: "
              f"--proj-dim none scores with the exact gradients at the same dim", file=sys.stderr)
    print(f"index {a.out} ({cfg.kind}): {n_pos} positive / {n_neg} negative pairs, dim {eng.featurizer.dim}, "
          f"{eng.featurizer.n_params} gradient parameters, config {eng.config_hash}")
    return 0


def _recorded_checkpoint(index: str) -> str | None:
    """The policy checkpoint an index records (None where it cannot be read: loading it says why). An output
    written into a checkpoint folder changes the folder's digest, and the index no longer loads."""
    from qoq.indexer.snapshot import recorded_checkpoint

    try:
        return recorded_checkpoint(index)  # (where the index will load it from: moved with it, perhaps)
    except Exception:  # noqa: BLE001 -- refused with its own message when the index is loaded
        return None


def cmd_rank(a: argparse.Namespace) -> int:
    from qoq.indexer.errors import InvalidInput, QoQError
    from qoq.indexer.formats import check_scores_path, default_scores_path, detect, write_back, write_back_path
    from qoq.indexer.formats.scores import check_scores_target, table_suffix, write_scores_table
    from qoq.indexer.index import ValidationIndex
    from qoq.indexer.storage import obs_keys_for, read_archive
    from qoq.indexer.trajectory import validate_archive

    if not (a.out or a.write_back or a.scores_out or a.filter_key_out or a.plot):
        raise InvalidInput("nothing to write: give --out, --write-back, --scores-out, --filter-key-out or --plot")
    if a.plot:
        from .rank_plot import check_plot_path

        check_plot_path(a.plot)
    if a.filter_key_out is not None:  # (before the archive is scored)
        from qoq.indexer.formats.filter_keys import check_filter_key_out

        check_filter_key_out(a.archive, a.filter_key_out, detect(a.archive), a.filter_key)
        if a.budget == 0:
            raise InvalidInput("--filter-key-out with --budget 0 would list no demo: robomimic cannot train on it")
    if a.out and table_suffix(a.out) == ".parquet":  # before the archive is scored (pyarrow there?)
        check_scores_path(a.out)
    for flag, value in (("--num-workers", a.num_workers), ("--block-size", a.block_size)):
        if value is not None and a.engine != "ray":  # (it was ignored without a word)
            raise InvalidInput(f"{flag} sets how Ray shares the work: it needs --engine ray")
    if a.scores_out:
        check_scores_path(a.scores_out)  # before the archive is scored and --out written
    back = (write_back_path(a.archive, a.scores_out, filter_key=a.filter_key).resolve()
            if a.write_back or a.scores_out else None)
    file_out([a.out, back, a.plot], [a.index, a.checkpoint or _recorded_checkpoint(a.index)], [a.archive],
              may_write_into=back and default_scores_path(
        a.archive, detect(a.archive), a.filter_key).resolve())  # (resolved as back is: a LeRobot folder via a symlink)
    if a.out and back is not None and Path(a.out).resolve() == back:
        raise InvalidInput(f"--out {a.out} is where the scores are written back: choose another path")
    if a.plot and Path(a.plot).resolve() in {Path(x).resolve() for x in (a.out, back) if x}:
        raise InvalidInput(f"--plot {a.plot} is where the scores go: choose another path")
    fmt = detect(a.archive)
    for target in (a.out, back):
        if target:
            check_scores_target(target, a.archive, fmt)
    meta = ValidationIndex.read_meta(a.index)
    keys = obs_keys_for(a.obs_keys, meta.get("obs_keys"), f"index {a.index}", meta.get("obs_keys_default"), a.archive)
    trajs = read_archive(a.archive, keys, a.filter_key)
    validate_archive(trajs, a.archive, meta.get("obs_dim"), meta.get("action_dim"))  # (the error names the archive)
    if a.budget is not None and a.budget > len(trajs):  # (every one was kept: a "curated" split of them all)
        split = f" (split {a.filter_key})" if a.filter_key else ""
        raise InvalidInput(f"--budget {a.budget} is more than the {len(trajs)} trajectories of {a.archive}{split}: "
                           f"every one would be kept; give at most {len(trajs)}")
    if a.engine == "ray":
        from qoq.indexer.ray_rank import rank_ray

        ranking, pair_scores = rank_ray(a.index, trajs, a.budget, a.aggregate, num_workers=a.num_workers or 2,
                              batch_size=a.batch_size, checkpoint=a.checkpoint, trajectories_per_block=a.block_size or 16,
                              own_ray=True)
    else:
        from qoq.indexer.engine import Engine

        eng = Engine.load(a.index, a.batch_size, checkpoint=a.checkpoint)
        ranking, pair_scores = eng.rank(trajs, a.budget, a.aggregate, progress=True)
    written, kept = [], [r for r in ranking if r.selected]
    labels = {t.trajectory_id: t.success for t in trajs}
    scores = [r.score for r in ranking if r.score == r.score]
    if len(scores) > 1 and max(scores) - min(scores) <= 1e-6:  # (a tied ranking was written as any other)
        note(f"every trajectory scored {scores[0]:.6g} (within 1e-6): the ranking tells them apart by id alone "
              "(is the negative set the validation set, or the policy untrained?)")
    doing = ""
    try:
        if a.filter_key_out is not None:  # (first: the write most likely to be refused, by a file held open)
            doing = f"{a.archive} mask/{a.filter_key_out}"
            from qoq.indexer.formats.filter_keys import write_filter_key

            write_filter_key(a.archive, a.filter_key_out, [r.trajectory_id for r in kept],
                             {"qoq_config_hash": ValidationIndex.read_config_hash(a.index),
                              "qoq_index": str(Path(a.index).resolve()), "qoq_aggregate": a.aggregate,
                              "qoq_budget": len(kept), "qoq_ranked": len(ranking), "qoq_ranked_filter_key": a.filter_key or ""})
            written.append(f"{a.archive} mask/{a.filter_key_out} ({len(kept)} demos: robomimic's "
                           f"train.hdf5_filter_key={a.filter_key_out})")
        if a.out:
            doing = str(a.out)
            write_scores_table(a.out, ranking, csv_whatever_suffix=table_suffix(a.out) != ".parquet")  # (.parquet was CSV text)
            written.append(str(a.out))
        if a.write_back or a.scores_out:
            doing = "the scores beside the archive"
            written.append(str(write_back(a.archive, ranking, a.scores_out, filter_key=a.filter_key)))
        if a.plot:
            doing = str(a.plot)
            from .rank_plot import rank_plot

            written.append(str(rank_plot(a.plot, ranking, pair_scores, [len(t) for t in trajs],
                                         [t.trajectory_id for t in trajs], labels)))
    except (OSError, QoQError) as e:  # ("[Errno 27] File too large" named no file; nor what was already written)
        if isinstance(e, OSError) and e.filename is None and doing:
            e.add_note(f"(while writing {doing})")
        if written:
            e.add_note(f"(written before this failed: {', '.join(written)})")
        raise
    msg = f"ranked {len(ranking)} trajectories, kept {len(kept)}; wrote {', '.join(written)}"
    if kept and all(labels[r.trajectory_id] is not None for r in kept):
        msg += f"; {sum(bool(labels[r.trajectory_id]) for r in kept)}/{len(kept)} kept are labelled successes"
    print(msg, file=sys.stdout)
    return 0


def cmd_import(a: argparse.Namespace) -> int:
    from qoq.indexer.formats import detect, obs_keys_used, read
    from qoq.indexer.storage import check_replaceable, write_zarr

    check_output(a.dst, check_replaceable, a.src)
    if holds_files(a.dst):  # (a recording's labels went without a word)
        note(f"{a.dst} is a QoQ store ({store_summary(a.dst)}): this import will replace it with {a.src}'s demos")
    fmt = detect(a.src) if a.format == "auto" else a.format
    trajs = read(a.src, a.obs_keys, a.filter_key, fmt)
    attrs = {"source": str(Path(a.src).resolve()), "source_format": fmt,
             "obs_keys": obs_keys_used(a.src, a.obs_keys, fmt, a.filter_key), "filter_key": a.filter_key}
    write_zarr(a.dst, trajs, attrs)
    print(f"imported {len(trajs)} trajectories ({sum(len(t) for t in trajs)} pairs, obs dim {trajs[0].obs.shape[1]}, "
          f"action dim {trajs[0].action.shape[1]}) from {fmt} {a.src} into {a.dst}")
    return 0
