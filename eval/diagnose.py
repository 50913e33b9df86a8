"""``qoq eval diagnose``: why does QoQ keep the trajectories it keeps? On a results folder of
``qoq eval paper`` (its data and all-data checkpoint), break the curation down by failure mode and
re-score under variants of the validation set, layers, projection and aggregation; optionally
(``retrain``) re-train the all-data policy differently (policy class, training length), re-score
with it and, with ``rollouts``, train the QoQ- and Behavior-Retrieval-curated sets the same way
and roll all three out."""
from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from qoq.indexer.config import ProjectorConfig
from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput
from qoq.indexer.policies import checkpoint_extra
from qoq.indexer.scoring import default_budget
from qoq.indexer.files import read_json, write_json_atomic
from qoq.indexer.storage import read_zarr

from .curation import by_trajectory
from .paired import with_context
from .phases import by_phase, phase_plot, phase_table

def variants(k: int | None = 8192) -> dict:
    """name: (validation store, layer patterns or None for the policy default, k, aggregate); ``k`` is
    the paper run's (``proj_dim`` in its results.json; None = exact gradients)."""
    kk = "exact" if k is None else k
    return {
        f"default (grasp-and-move validation, blocks+head, k={kk}, max)": ("validation_grasp_move", None, k, "max"),
        "full validation demos (with reaching)": ("validation", None, k, "max"),
        "head only": ("validation_grasp_move", ["ln_f.*", "head.*"], k, "max"),
        "all parameters": ("validation_grasp_move", ["*"], k, "max"),
        "k = 32768": ("validation_grasp_move", None, 32768, "max"),
        "mean influence": ("validation_grasp_move", None, k, "mean"),
    }


RECORDING = ("n_pairs", "n_train", "n_validation", "seed", "failure_mix")  # what a recording is of (stats.json)
RETRAIN = {
    # key: (description, policy class, training-steps multiplier) -- the rest as in the paper run
    "transformer_x4": ("transformer trained 4x longer", "transformer", 4),
    "mlp": ("Gaussian MLP instead of the transformer", "mlp", 1),
    "flow": ("flow-matching policy (gradients of the flow-matching loss, not a Gaussian NLL)", "flow", 1),
}


def _breakdown(train, scores, budget, labels, meta, modes) -> dict:
    cur, scored = by_trajectory("qoq", train, scores, budget)
    ranking = list(scored)
    kept = {t.trajectory_id for t in cur.trajectories}
    return {"curation_accuracy": cur.accuracy(labels), "curated": cur,
            "kept_by_mode": dict(sorted(Counter(meta[t]["mode"] for t in kept).items())),
            "mean_rank_by_mode": {m: sum(ranking.index(t) + 1 for t in ranking if meta[t]["mode"] == m) / n
                                  for m, n in modes.items()}}


def retrained(d: Path, key: str, seed: int, rollouts: int, train, budget, labels, meta, modes,
              progress: bool = True) -> dict:
    """Variant ``key`` of RETRAIN: train the all-data policy that way, score, break down; with
    ``rollouts`` > 0 also train the QoQ and Behavior Retrieval curated sets that way and roll out."""
    from dataclasses import replace

    from .behavior_retrieval import behavior_retrieval_scores
    from .curation import by_pair, pair_budget
    from .experiment import PaperConfig, Runner

    desc, policy, mult = RETRAIN[key]
    known = PaperConfig.__dataclass_fields__
    base = {k: (tuple((n, tuple(p)) for n, p in v) if k == "ablation_layers" and v is not None
                else tuple(v) if isinstance(v, list) else v)
            for k, v in json.loads((d / "results.json").read_text())["config"].items() if k in known}
    cfg = replace(PaperConfig(**base), policy=policy, train_steps=int(base.get("train_steps", 2000) * mult),
                  rollouts=rollouts or base.get("rollouts", 50))
    runner = Runner(cfg, d / "diagnose" / key, progress=progress)
    try:
        ckpt = runner.train(train, "all_data", seed)
        scores = runner.engine(ckpt, _validation(d, "validation_grasp_move"), seed=seed).score(train)["max"]
        out = _breakdown(train, scores, budget, labels, meta, modes)
        cur = out.pop("curated")
        out.update(description=desc, policy=policy, train_steps=cfg.train_steps, seed=seed)
        if rollouts:
            br = behavior_retrieval_scores(train, read_zarr(d / "data" / "validation.zarr"), seed=seed, steps=cfg.br_steps,
                                           progress=progress)
            brc = by_pair("behavior_retrieval", train, br, pair_budget(train, budget))
            out["success_rate"] = {
                "all_data": runner.success(ckpt, seed).success_rate,
                "qoq": runner.success(runner.train(cur.trajectories, "qoq", seed), seed).success_rate,
                "behavior_retrieval": runner.success(runner.train(brc.trajectories, "behavior_retrieval", seed,
                                                                  brc.pair_masks), seed).success_rate,
                "rollouts": cfg.rollouts, "seed": seed}
        return out
    except BaseException:
        runner.close(abort=True)
        raise
    finally:
        runner.close()


def kept_retrained(before: dict, data: dict, training_id: str | None, budget: int | None = None) -> dict:
    """The re-trained variants of an earlier diagnosis (``before``) that still hold: those trained on
    this recording (``data``) under this paper run's settings (``training_id``); the rest are dropped,
    with a line saying why. (Absent from ``before``: written before that was noted; cannot tell, kept.)"""
    same_data = before.get("data") in (None, data)
    same_run = "training_id" not in before or before["training_id"] == training_id  # (absent: cannot tell)
    same_budget = budget is None or before.get("budget") in (None, budget)  # (their curated sets are of it)
    if same_data and same_run and same_budget:
        return before.get("retrained", {})
    if before.get("retrained"):
        why = (f"another recording ({before.get('data')}, now {data})" if not same_data else
               f"another `qoq eval paper` run's settings (training_id {before.get('training_id')}, now {training_id})"
               if not same_run else f"another budget ({before.get('budget')}, now {budget})")
        print(f"dropped re-trained variants {sorted(before['retrained'])}: they were trained on {why}", file=sys.stderr)
    return {}


def _validation(d: Path, store: str) -> list:
    """A validation store of the paper run; the cropped one with its demos' earlier observations as
    context (the observation windows of its first pairs, as in the paper run)."""
    trajs = read_zarr(d / "data" / f"{store}.zarr")
    return with_context(trajs, read_zarr(d / "data" / "validation.zarr")) if store == "validation_grasp_move" else trajs


def diagnose(results_dir: str | Path, seed: int = 0, retrain: tuple[str, ...] = (), rollouts: int = 0,
             retrain_seeds: tuple[int, ...] = ()) -> dict:
    """``seed`` picks the paper run's all-data checkpoint for the scoring variants; re-trained
    variants run once per seed of ``retrain_seeds`` (default: ``seed``), kept as ``KEY/seedN``."""
    d = Path(results_dir)
    res = d / "results.json"
    if not res.is_file():  # (an interrupted first run: its data/ and checkpoints may be of any settings)
        raise InvalidInput(f"{d}: no results.json, so not a finished `qoq eval paper` run: run it to the end first")
    results = read_json(res, "paper results")
    if not (isinstance(results, dict) and all(isinstance(results.get(k, {}), dict) for k in ("config", "data"))):
        raise InvalidInput(f"{res} is not the results of a `qoq eval paper` run")
    if not (d / "data" / "stats.json").is_file():
        raise InvalidInput(f"{d}/data/stats.json: no such file (the recording of the run)")
    stats = read_json(d / "data" / "stats.json", "dataset stats")
    if not isinstance(stats, dict) or not isinstance(stats.get("trajectory_meta"), dict):
        raise InvalidInput(f"{d}/data/stats.json is not the stats of a `qoq eval paper` recording")
    recorded = {k: stats.get(k) for k in RECORDING}
    ran = {k: results.get("data", {}).get(k) for k in RECORDING}
    if "data" in results and ran != recorded:
        raise InvalidInput(f"{d}/data was recorded for other settings ({recorded}) than results.json's run ({ran}; "
                           "an interrupted rerun with another --pairs/--validation/--failure-mix?): rerun `qoq eval "
                           "paper` there to the end")
    run, training_id = results.get("config", {}), results.get("training_id")  # (None: a run before it was recorded)
    policy, run_k = run.get("policy", "transformer"), run.get("proj_dim", 8192)
    train = read_zarr(d / "data" / "train.zarr")
    meta = stats["trajectory_meta"]["train"]
    ckpt = d / "checkpoints" / f"all_data_seed{seed}.pt"
    if not ckpt.is_file():  # before anything is written: a typo must not replace an earlier diagnosis
        have = sorted(p.stem.removeprefix("all_data_seed") for p in (d / "checkpoints").glob("all_data_seed*.pt"))
        raise InvalidInput(f"{ckpt}: no such checkpoint (the paper run has seeds {', '.join(have) or 'none'})")
    if training_id is not None and checkpoint_extra(ckpt).get("training_id") != training_id:
        raise InvalidInput(f"{ckpt} is a leftover of an earlier `qoq eval paper` run in {d} with other settings; "
                           f"the run in results.json trained seeds {results.get('seeds')}: pick one of those, or "
                           "rerun `qoq eval paper` with enough --seeds")
    # which recording the diagnosis is of: re-trained variants of another recording are dropped, not shown
    data = recorded
    labels = {t.trajectory_id: bool(t.success) for t in train}
    # the run's own budget (its --budget, or the default it worked out); a run before it was recorded: the default
    budget = results.get("budget") or default_budget(len(train), [t.success for t in train])
    modes = Counter(meta[t.trajectory_id]["mode"] for t in train)
    out: dict = {"checkpoint": str(ckpt), "data": data, "budget": budget, "modes": dict(modes), "variants": {}}
    if training_id is not None:  # (a run from before it was recorded: absent, so "cannot tell" stays that)
        out["training_id"] = training_id
    for name, (val, layers, k, agg) in variants(run_k).items():
        try:
            eng = Engine.create(policy, ckpt, layers, ProjectorConfig(k, seed),  # (the run's projection of seed)
                                k_over_d_ok=True)
        except InvalidInput as e:  # e.g. layer patterns of another policy class
            out["variants"][name] = {"skipped": str(e)}
            continue
        print(f"variant {name}", file=sys.stderr, flush=True)
        eng.add_validation(_validation(d, val), progress=True)
        scores = eng.score(train, (agg,), progress=True)[agg]
        out["variants"][name] = _breakdown(train, scores, budget, labels, meta, modes)
        out["variants"][name].pop("curated")
        if "phases" not in out:  # the default variant (the first): where along the demos the scores part
            out["phases"] = by_phase(train, scores, meta)
            (d / "plots").mkdir(exist_ok=True)
            phase_plot(d / "plots" / "score_by_phase.png", train, scores, meta)
    before = json.loads((d / "diagnosis.json").read_text()) if (d / "diagnosis.json").exists() else {}
    # earlier retrained variants are kept (they are expensive) -- if they were trained on this recording
    out["retrained"] = kept_retrained(before, data, training_id, budget)
    for key in retrain:
        if key not in RETRAIN:
            raise InvalidInput(f"unknown retrain variant {key!r}: choose from {sorted(RETRAIN)}")
    for key in retrain:
        for s in retrain_seeds or (seed,):
            out["retrained"][f"{key}/seed{s}"] = retrained(d, key, s, rollouts, train, budget, labels, meta, modes)
            write_json_atomic(d / "diagnosis.json", out)  # an hour of work each: keep what is done
    write_json_atomic(d / "diagnosis.json", out)
    return out


def _num(x: float | None, spec: str) -> str:
    """A number as kept in diagnosis.json: an undefined one (NaN, stored as null) reads n/a."""
    return "n/a" if x is None or x != x else format(x, spec)


def _pct(x: float | None) -> str:
    return _num(None if x is None else 100 * x, ".1f")


def format_diagnosis(out: dict) -> str:
    modes = sorted(out["modes"])
    lines = [f"budget {out['budget']}; training trajectories by mode: {_counts(out['modes'])}; scored with "
             f"{out.get('checkpoint', 'the all-data checkpoint')} (training_id "
             f"{out.get('training_id', 'unknown (a run before it was recorded)')}). Mean rank: 1 = the best "
             "score, so a failure mode ranked well is one the variant mistakes for success.", "",
             "| variant | curation accuracy | kept bad demos by mode | mean rank by mode |", "|---|---|---|---|"]
    for name, v in out["variants"].items():
        if "skipped" in v:
            lines.append(f"| {name} | skipped: {v['skipped']} | | |")
            continue
        bad = {m: c for m, c in v["kept_by_mode"].items() if m != "good"}
        ranks = ", ".join(f"{m} {_num(v['mean_rank_by_mode'].get(m), '.0f')}" for m in modes)
        lines.append(f"| {name} | {_pct(v['curation_accuracy'])} | {_counts(bad) or 'none'} | {ranks} |")
    if out.get("phases"):
        lines += ["", "Pair scores by phase of the demo (default variant; reach: before the grasp, carry: grasp to "
                  "release; plot: plots/score_by_phase.png):", "", *phase_table(out["phases"])]
    if out.get("retrained"):
        lines += ["", "Re-trained all-data policy (grasp-and-move validation, default layers, k as in the run):", "",
                  "| variant | training steps | curation accuracy | kept bad demos by mode | mean rank by mode "
                  "| success: all data / QoQ / Behavior Retrieval |", "|---|---|---|---|---|---|"]
        for v in out["retrained"].values():
            bad = {m: c for m, c in v["kept_by_mode"].items() if m != "good"}
            ranks = ", ".join(f"{m} {_num(v['mean_rank_by_mode'].get(m), '.0f')}" for m in modes)
            sr = v.get("success_rate")
            succ = (f"{100 * sr['all_data']:.0f} / {100 * sr['qoq']:.0f} / {100 * sr['behavior_retrieval']:.0f} % "
                    f"({sr['rollouts']} rollouts, seed {sr['seed']})") if sr else "not rolled out"
            lines.append(f"| {v['description']} (seed {v.get('seed', 0)}) | {v['train_steps']} | "
                         f"{_pct(v['curation_accuracy'])} | {_counts(bad) or 'none'} | {ranks} | {succ} |")
        lines += _across_seeds(out["retrained"])
    return "\n".join(lines)


def _counts(by_mode: dict) -> str:
    """``toss 3, drop 1`` (the table showed Python's ``{'toss': 3, 'drop': 1}``)."""
    return ", ".join(f"{m} {n}" for m, n in by_mode.items())


def _across_seeds(retrained: dict) -> list[str]:
    """Mean +- std over the seeds of each re-trained variant run with rollouts on more than one seed."""
    from .metrics import mean_std

    groups: dict[str, list[dict]] = {}
    for key, v in retrained.items():
        if v.get("success_rate"):
            groups.setdefault(key.split("/")[0], []).append(v)
    rows = []
    for vs in groups.values():
        if len(vs) < 2:
            continue
        cells = [mean_std([v["curation_accuracy"] for v in vs])] + [
            mean_std([v["success_rate"][m] for v in vs]) for m in ("all_data", "qoq", "behavior_retrieval")]
        rows.append(f"| {vs[0]['description']} | seeds {', '.join(str(v.get('seed', 0)) for v in vs)} | "
                    + " | ".join(f"{100 * c['mean']:.1f} ± {100 * c['std']:.1f}" for c in cells) + " |")
    if not rows:
        return []
    return ["", "Across seeds (mean ± std):", "",
            "| variant | seeds | curation accuracy % | success all data % | success QoQ % | success Behavior Retrieval % |",
            "|---|---|---|---|---|---|", *rows]
