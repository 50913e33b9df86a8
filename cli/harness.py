"""Evaluation subcommands: ``qoq eval make-paired``, ``qoq eval paper`` (and ``qoq demo``)."""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

from .argtypes import K_UNSET, nonneg_float, nonneg_int, positive_int, proj_dim, resolve_k, seed, small_k_note

SIM_MISSING = ("the MuJoCo harness needs the 'sim' extra: pip install torch==2.13.0 && pip install -e '.[sim]' "
               "(mujoco 3.3.x, robosuite 1.5.1)")


def _require_sim(command: str) -> bool:
    try:
        import mujoco  # noqa: F401

        from qoq.eval.env import import_robosuite

        import_robosuite()  # (a bare import printed robosuite's five optional-extra warnings on every command)
    except ImportError as e:
        print(f"qoq {command}: error: {SIM_MISSING} ({e})", file=sys.stderr)
        return False
    return True


_MIX_HELP = ("share of each failure mode among the bad demos (default toss=0.6,drop=0.2,wrong_bin=0.2; "
             "'toss' alone = the real Can-paired dataset's failure)")


def _mix(s: str) -> tuple:
    from qoq.eval.paired import parse_failure_mix

    try:
        return parse_failure_mix(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def register(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser("eval", help="MuJoCo/robosuite evaluation harness").add_subparsers(dest="eval_cmd", required=True)
    mp = ev.add_parser("make-paired", help="record a Can-paired dataset (good + bad demo per initialisation)")
    mp.add_argument("--task", choices=["can"], default="can", help="robosuite task")
    mp.add_argument("--pairs", type=positive_int, default=100, help="good/bad demo pairs (one initialisation each)")
    mp.add_argument("--validation", type=positive_int, default=10, help="held-out good demos for the validation set")
    mp.add_argument("--seed", type=seed, default=0, help="seed of the initialisations and the scripted expert")
    mp.add_argument("--failure-mix", type=_mix, default=None, metavar="MODE=SHARE,...",
                    help=_MIX_HELP)
    mp.add_argument("--out", required=True, help="training store NAME.zarr; validation goes to "
                    "NAME_validation.zarr and NAME_validation_grasp_move.zarr, stats to NAME_stats.json")
    mp.set_defaults(func=cmd_make_paired)

    paper_help = ("the paper's simulation experiment: curation accuracy, success rates, ablations (QoQ, mean influence, "
                  "Behavior Retrieval, random, all data and an oracle that keeps the demos the simulator labels "
                  "successful, a reference for what curation without mistakes gives)")
    pp = ev.add_parser("paper", help=paper_help, description=paper_help)
    pp.add_argument("--task", choices=["can"], default="can", help="robosuite task")
    pp.add_argument("--seeds", type=positive_int, default=3, help="seeds 0..N-1, each a training (initial weights, batches, the random baseline) and its "
                    "rollouts; the demos are recorded once, for every seed")
    pp.add_argument("--out", required=True, help="results directory: new, empty, or one qoq eval paper wrote (a rerun "
                    "reuses its recorded demos when the recording's settings match); any other folder is refused")
    pp.add_argument("--pairs", type=positive_int, default=100, help="good/bad demo pairs to record (shared by every seed)")
    pp.add_argument("--validation", type=positive_int, default=10, help="held-out good demos, the validation set")
    pp.add_argument("--rollouts", type=positive_int, default=50, help="rollouts per trained policy")
    pp.add_argument("--rollout-horizon", type=positive_int, default=250, help="steps a rollout may take to succeed")
    pp.add_argument("--rollout-workers", type=positive_int, default=2, help="simulator processes for rollouts")
    pp.add_argument("--policy", choices=["transformer", "mlp", "flow"], default="transformer", help="built-in policy")
    pp.add_argument("--width", type=positive_int, default=128, help="policy width (qoq train's is 256)")
    pp.add_argument("--history", type=positive_int, default=4, help="observation window (qoq train's transformer's is 8)")
    pp.add_argument("--train-steps", type=positive_int, default=2000, help="BC training steps per policy")
    pp.add_argument("--proj-dim", type=proj_dim, default=K_UNSET,
                    help="OPORP bins k ('none' = exact; default 8192, or exact when the policy's default layers hold "
                         "at most 8192 gradient parameters; refused above the gradient size)")
    pp.add_argument("--br-steps", type=positive_int, default=3000, help="Behavior Retrieval VAE training steps")
    pp.add_argument("--ks", type=lambda s: tuple(proj_dim(x) for x in s.split(",")),
                    help="OPORP k ablation, comma-separated ('none' = exact; default 1024,4096,8192,32768,none, "
                         "those over the policy's gradient size left out)")
    pp.add_argument("--no-ablation-training", action="store_true", help="ablations report curation accuracy only")
    pp.add_argument("--no-resume", action="store_true",
                    help="run every seed again (default: a rerun in --out takes the seeds an interrupted run of the "
                         "same settings, data and code finished, from OUT/progress/)")
    pp.add_argument("--replace", action="store_true",
                    help="let a run of other settings replace the finished results in --out (refused without it; "
                         "more --seeds of the same settings extend a run and need no --replace)")
    pp.add_argument("--failure-mix", type=_mix, default=None, metavar="MODE=SHARE,...", help=_MIX_HELP)
    pp.add_argument("--budget", type=positive_int, default=None,
                    help="trajectories each curation method keeps (default: as many as the training set holds "
                    "successful demos; the oracle keeps the successful ones, at most this many); at most 2 x --pairs")
    pp.set_defaults(func=cmd_paper)
    dg = ev.add_parser("diagnose", help="break a paper run's curation down by failure mode under scoring variants, and its "
                       "pair scores by phase of the demo (reach / carry / after release)")
    dg.add_argument("--results", required=True, help="results folder of 'qoq eval paper'")
    dg.add_argument("--seed", type=nonneg_int, default=0, help="which seed's all-data checkpoint to score with")
    dg.add_argument("--retrain", nargs="+", action="extend", default=[], metavar="VARIANT",
                    help="also re-train the all-data policy as: transformer_x4 (4x the training steps), mlp, flow "
                    "(flow-matching policy and loss); "
                    "kept in diagnosis.json across calls")
    dg.add_argument("--retrain-seeds", type=seed, nargs="+", action="extend", default=[], metavar="SEED",
                    help="seeds to re-train with (default: --seed); results are kept per variant and seed")
    dg.add_argument("--rollouts", type=nonneg_int, default=0,
                    help="with --retrain: train the QoQ / Behavior Retrieval curated sets the same way and roll "
                    "out this many episodes each (needs the sim extra)")
    dg.set_defaults(func=cmd_diagnose)
    register_demo(sub)


def register_demo(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="end-to-end demo: generate demos, train, index, serve, stream, rank, report")
    d.add_argument("--out", default="qoq_demo",
                   help="output folder (default ./qoq_demo): new, empty, or one an earlier qoq demo wrote, whose "
                        "outputs are replaced; any other folder is refused")
    d.add_argument("--pairs", type=positive_int, default=12, help="good/bad demo pairs to record (default 12)")
    d.add_argument("--validation", type=positive_int, default=4, help="held-out good demos, the validation set (default 4)")
    d.add_argument("--train-steps", type=positive_int, default=800, help="BC training steps (default 800)")
    d.add_argument("--policy", choices=["transformer", "mlp", "flow"], default="transformer",
                   help="built-in policy (default transformer)")
    d.add_argument("--width", type=positive_int, default=64, help="policy width (default 64)")
    d.add_argument("--proj-dim", type=proj_dim, default=K_UNSET, help="OPORP bins k, or 'none' for exact gradients "
                   "(default 4096, or exact when the policy holds at most 4096 gradient parameters; refused above the "
                   "gradient size)")
    d.add_argument("--stations", type=positive_int, default=8, help="simulated teleop stations (default 8)")
    d.add_argument("--hz", type=nonneg_float, default=20.0,
                   help="sensor rate per station (default 20; 0 = as fast as the server answers)")
    d.add_argument("--seed", type=seed, default=0, help="seed of the recording, training and projection (default 0)")
    d.set_defaults(func=cmd_demo)


def cmd_demo(a: argparse.Namespace) -> int:
    if not _require_sim("demo"):
        return 3
    from qoq.eval.demo import DemoConfig, StageError, run_demo

    cfg = DemoConfig(pairs=a.pairs, n_validation=a.validation, seed=a.seed, policy=a.policy, width=a.width,
                     train_steps=a.train_steps, stations=a.stations, hz=a.hz)
    cfg = dataclasses.replace(cfg, proj_dim=resolve_k(a.proj_dim, DemoConfig.proj_dim, cfg.gradient_params()))
    if k_note := small_k_note(cfg.proj_dim):
        print(k_note, file=sys.stderr)

    try:
        return run_demo(cfg, Path(a.out))
    except StageError as e:
        print(f"qoq demo: {e}", file=sys.stderr)
        return 1


def cmd_diagnose(a: argparse.Namespace) -> int:
    from qoq.eval.diagnose import RETRAIN, diagnose, format_diagnosis

    unknown = [k for k in a.retrain if k not in RETRAIN]
    if unknown:  # (before the scoring variants: it was found after minutes of them)
        print(f"qoq eval diagnose: error: unknown --retrain variant {unknown[0]!r} (one of {', '.join(RETRAIN)})",
              file=sys.stderr)
        return 2
    if (a.rollouts or a.retrain_seeds) and not a.retrain:  # (they were ignored without a word)
        print("qoq eval diagnose: error: --rollouts and --retrain-seeds apply to --retrain variants: name them "
              "with --retrain", file=sys.stderr)
        return 2
    if a.rollouts and not _require_sim("eval diagnose"):
        return 3
    from qoq.eval.folders import hold_folder

    held = hold_folder(Path(a.results), "--results") if Path(a.results).is_dir() else contextlib.nullcontext()
    with held:
        text = format_diagnosis(diagnose(a.results, a.seed, tuple(a.retrain), a.rollouts, tuple(a.retrain_seeds)))
        Path(a.results, "diagnosis.md").write_text("# Curation by failure mode\n\n" + text + "\n")
    print(text)
    print(f"wrote {a.results}/diagnosis.json and diagnosis.md")
    return 0


def cmd_make_paired(a: argparse.Namespace) -> int:
    if not _require_sim("eval make-paired"):
        return 3
    from qoq.eval.paired import BAD_MODE_MIX, check_stats_replaceable, make_paired, write_recording
    from qoq.indexer.storage import check_replaceable

    out = Path(a.out)
    stem = out.with_suffix("") if out.suffix == ".zarr" else out
    from .outputs import holds_files, note, store_summary

    for path in (out, f"{stem}_validation.zarr", f"{stem}_validation_grasp_move.zarr"):
        check_replaceable(path)  # before minutes of recording
    if holds_files(out):  # (a rerun replaced the recording without the note import gives)
        note(f"{out} holds a recording ({store_summary(str(out))}): this run will replace it and its validation "
              "stores")
    check_stats_replaceable(f"{stem}_stats.json")  # (a user's file of that name was deleted)
    Path(f"{stem}_stats.json").unlink(missing_ok=True)  # it describes the stores: gone until they are rewritten
    train, val, stats = make_paired(a.pairs, a.validation, a.seed, progress=True, return_stats=True,
                                    failure_mix=a.failure_mix or BAD_MODE_MIX)
    write_recording({"train": out, "validation": f"{stem}_validation.zarr", "validation_grasp_move":
                     f"{stem}_validation_grasp_move.zarr", "stats": f"{stem}_stats.json"}, train, val, stats, a.seed, a.task)
    modes = ", ".join(f"{m} {v['count']}" for m, v in stats.get("modes", {}).items() if m != "good" and v.get("count"))
    print(f"wrote {out} ({len(train)} demos: {sum(bool(t.success) for t in train)} successful; bad demos by "
          f"failure mode: {modes or 'none'}), {stem}_validation.zarr ({len(val)}), "
          f"{stem}_validation_grasp_move.zarr (the same demos cut to their grasp-and-move part, with the "
          f"observations before the cut as their context) and {stem}_stats.json; scripted good demos "
          f"succeed {100 * stats['scripted_success_rate']:.1f} % on the first try, bad demos fail "
          f"{100 * stats['bad_failure_rate']:.1f} %")
    return 0


def cmd_paper(a: argparse.Namespace) -> int:
    if a.budget is not None and a.budget > 2 * a.pairs:  # before minutes of recording
        print(f"qoq eval paper: error: --budget {a.budget} is more than the {2 * a.pairs} training demos of "
              f"--pairs {a.pairs} (a good and a bad demo per pair)", file=sys.stderr)
        return 2
    if not _require_sim("eval paper"):
        return 3
    from qoq.eval.experiment import PaperConfig, Runner, check_paper_out
    from qoq.eval.paper_config import seeds_before, settings_replaced
    from qoq.indexer.featurize import check_proj_dim

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = PaperConfig(task=a.task, pairs=a.pairs, n_validation=a.validation, seeds=a.seeds, rollouts=a.rollouts,
                      rollout_horizon=a.rollout_horizon, rollout_workers=a.rollout_workers, policy=a.policy, width=a.width, history=a.history,
                      train_steps=a.train_steps, br_steps=a.br_steps,
                      ablation_success=not a.no_ablation_training, budget=a.budget,
                      **({"failure_mix": a.failure_mix} if a.failure_mix else {}))
    d = cfg.check_policy()  # before the folder is touched (a refused flag deleted an earlier run's diagnosis)
    cfg = dataclasses.replace(cfg, proj_dim=resolve_k(a.proj_dim, PaperConfig.proj_dim, d))  # (k over d: refused)
    if k_note := small_k_note(cfg.proj_dim):
        print(k_note, file=sys.stderr)
    ks = a.ks or tuple(k for k in cfg.ablation_ks if k is None or k <= d)
    if len(ks) < len(a.ks or cfg.ablation_ks):
        print(f"note: the k ablation leaves out the default ks over the policy's {d} gradient parameters "
              f"(--ks {','.join('none' if k is None else str(k) for k in ks)})", file=sys.stderr)
    for k in ks:  # before minutes of recording and training (a k of 1e9 failed in the ablation)
        check_proj_dim(k, d, "--ks:")
    cfg = dataclasses.replace(cfg, ablation_ks=ks)
    check_paper_out(Path(a.out))  # before minutes of recording: no user's folder is written into
    replaced = settings_replaced(Path(a.out), cfg)
    if replaced and not a.replace:  # (a typo'd flag deleted an hour's results, and the recording, without a word)
        print(f"qoq eval paper: error: {a.out} holds the finished results of a run with other settings "
              f"({'; '.join(replaced)}): this run would replace them. Pass --replace to do so, or another --out",
              file=sys.stderr)
        return 2
    if replaced:
        print(f"note: replacing the results in {a.out} ({'; '.join(replaced)})", file=sys.stderr)
    elif (before := seeds_before(Path(a.out)) or 0) > a.seeds:
        print(f"note: {a.out} holds the results of {before} seeds; this run rewrites them with seeds 0..{a.seeds - 1} "
              f"(the other seeds stay in {a.out}/progress/: --seeds {before} takes them back)", file=sys.stderr)
    t0 = time.perf_counter()
    from qoq.eval.folders import hold_folder

    with hold_folder(Path(a.out)):
        res = Runner(cfg, Path(a.out), resume=not a.no_resume).run()
    for m, r in res["methods"].items():
        print(f"{m:20s} curation accuracy {100 * r['curation_accuracy']['mean']:5.1f} ± {100 * r['curation_accuracy']['std']:4.1f}"
              f"   success {100 * r['success_rate']['mean']:5.1f} ± {100 * r['success_rate']['std']:4.1f}")
    w = {k: None if v != v else round(v, 3) for k, v in res["kendall_w"].items()}  # (NaN: one seed; not JSON)
    print(f"kendall W: {json.dumps(w)}")
    print(f"wrote {a.out}/results.json, results.md, plots/ in {time.perf_counter() - t0:.0f} s")
    return 0
