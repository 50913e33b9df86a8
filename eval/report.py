"""``results.md`` (the tables, beside the paper's numbers) and PNG plots for ``qoq eval paper``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from qoq.indexer.engine import Engine
from qoq.indexer.scoring import split_by_trajectory
from qoq.indexer.trajectory import Trajectory

from .metrics import pooled_success

# The paper's Robomimic Can-paired numbers (Table I, Fig. 2); Kendall's W is from its appendix table,
# which is of the multi-object curation experiment (real robot), not of Can.
PAPER = {
    "curation_accuracy": {"qoq": (99.4, 0.3), "behavior_retrieval": (67.8, 0.7), "flow_retrieval": (56.9, 0.2),
                          "all_data": (55.4, None)},
    "success_rate": {"qoq": (99.2, None), "flow_retrieval": (76.0, None)},
    "kendall_w": {"qoq": 0.7713, "behavior_retrieval": 0.3287, "flow_retrieval": 0.7026},
}
LABEL = {"qoq": "QoQ", "mean_influence": "Mean influence", "behavior_retrieval": "Behavior Retrieval",
         "random": "Random", "all_data": "All data", "flow_retrieval": "Flow Retrieval",
         "oracle": "Oracle (simulator labels)"}
COLOR = {"all_data": "C0", "behavior_retrieval": "C1", "mean_influence": "C2", "qoq": "C3", "oracle": "C7",
         "random": "C8"}  # (one per method in every plot: QoQ was red in one, green in the next)


def _pct(ms: dict) -> str:
    of = len(ms.get("values", ()))  # (a seed that selected nothing is NaN, out of the mean: say so)
    short = f" ({ms['n']} of {of} seeds)" if ms["n"] < of else ""
    if ms["n"] == 0:
        return "—" + short
    if ms["n"] == 1:  # (one seed: no spread to show)
        return f"{100 * ms['mean']:.1f}{short}"
    return f"{100 * ms['mean']:.1f} ± {100 * ms['std']:.1f}{short}"


def _pooled_table(results: dict) -> list[str]:
    """Every method's rollouts pooled over the seeds: a Wilson 95 % interval (rollouts as independent), a
    t-interval over the seeds (their training's variation in it) and the exact McNemar test against QoQ (its
    rollouts paired by initialisation)."""
    pooled = pooled_success(results.get("per_seed", []), list(results["methods"]))
    if not pooled:
        return []
    n_seeds = len(results.get("per_seed", []))
    rows = ["## Success over all rollouts (pooled over seeds; every method from the same initialisations)", "",
            f"Wilson's interval and McNemar's test take the rollouts as independent given the trained policies, so "
            f"the seed-to-seed variation of training is not in them; it is in the t-interval over the {n_seeds} "
            "seeds' rates (wide with few seeds). McNemar's test pairs each rollout with QoQ's from the same "
            f"initialisation; {len(pooled) - 1} comparisons, no correction for multiplicity.", "",
            "| Method | successes / rollouts | % | Wilson 95 % | t 95 % over seeds | exact McNemar p vs QoQ |",
            "|---|---|---|---|---|---|"]

    def interval(lo: float, hi: float) -> str:
        return f"{100 * lo:.1f} – {100 * hi:.1f}" if lo == lo else "—"

    for m, v in pooled.items():
        p = v.get("mcnemar_p_vs_qoq")
        rate = f"{100 * v['successes'] / v['episodes']:.1f}" if v["episodes"] else "—"
        rows.append(f"| {LABEL[m]} | {v['successes']} / {v['episodes']} | {rate} | {interval(*v['wilson95'])} | "
                    f"{interval(*v['seeds_t95'])} | " + ("—" if p is None else f"{p:.2g}") + " |")
    return rows + [""]


def _failed_kept_table(results: dict) -> list[str]:
    """Each method's kept failed demos by failure mode, seed by seed (what slips through, not only how much)."""
    by = results.get("failed_kept_by_mode") or {}
    if not by:
        return []
    modes = list(next(iter(by.values())))
    recorded = results.get("data", {}).get("modes", {})
    head = [f"{mode} (of {recorded[mode]['count']}), per seed" if isinstance(recorded.get(mode), dict) else
            f"{mode}, per seed" for mode in modes]  # (cells "2 / 1" under "toss (of 2)" read as "2 of 1")
    rows = ["## Failed demos kept, by failure mode (seed by seed)", "",
            "A demo counts when the simulator labels it failed and any of its pairs is kept (Behavior Retrieval "
            "keeps pairs); columns are the modes the demos were scripted in (\"good\": a good demo that failed).", "",
            "| Method | " + " | ".join(head) + " |", "|---|" + "---|" * len(modes)]
    for m, counts in by.items():
        rows.append(f"| {LABEL.get(m, m)} | " + " | ".join(", ".join(str(c) for c in counts[mode]) for mode in modes) + " |")
    return rows + [""]


def _k_text(results: dict) -> str:
    """OPORP's k, and whether it compressed the chosen layers' gradients at all."""
    k, n = results["config"]["proj_dim"], results.get("n_gradient_params")
    if k is None:
        return "exact gradients" + (f" ({n:,} parameters)" if n else "")
    if n is not None and n <= k:
        return f"OPORP k = {k} (no fewer bins than the {n:,} gradient parameters: not compressed)"
    return f"OPORP k = {k}" + (f" ({n:,} gradient parameters)" if n else "")


UNDERTRAINED = 0.8  # an oracle success rate under it: the success columns compare little


def _paper(kind: str, m: str) -> str:
    v = PAPER[kind].get(m)
    if v is None:
        return "—"
    return f"{v[0]:.1f}" + (f" ± {v[1]:.1f}" if v[1] is not None else "")


def write_report(out: Path, results: dict, train: Sequence[Trajectory], dump: dict) -> None:
    out = Path(out)
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    written = _plots(plots, results, train, dump)  # (link these alone: an --out reused may hold older ones)
    cfg = results["config"]
    lines = [
        "# QoQ on the Can-paired replica",
        "",
        f"{results['n_train_trajectories']} training trajectories ({results['n_successful_train_trajectories']} "
        f"successful, {results['n_train_pairs']} pairs), {cfg['n_validation']} validation demos, "
        f"{len(results['seeds'])} seeds, {cfg['rollouts']} rollouts per policy, budget N = {results['budget']} "
        f"trajectories ({results['pair_budget']} pairs for pair-wise methods). Policy: {cfg['policy']} "
        f"(width {cfg['width']}, history {cfg['history']}, {cfg['train_steps']} steps), {_k_text(results)}.",
        f"Scripted expert: good demos succeed {100 * results['data'].get('scripted_success_rate', float('nan')):.1f} % "
        f"on the first try; bad demos fail {100 * results['data'].get('bad_failure_rate', float('nan')):.1f} % "
        f"(failure modes: {_mix_text(cfg.get('failure_mix'), results['data'].get('modes'))}).",
        "",
        "## Curation accuracy and success rate (%, mean ± population std over seeds, ddof 0)",
        "",
        "Every seed uses the same recorded demos (training and validation); seeds vary the policies' initial "
        "weights, the training batches, Behavior Retrieval's VAE and the rollout initialisations, so the spread "
        "is that of training and rollouts, not of which demos were recorded or chosen for validation.",
        "",
        "| Method | Curation accuracy | Paper | Success rate | Paper |",
        "|---|---|---|---|---|",
    ]
    for m, r in results["methods"].items():
        lines.append(f"| {LABEL[m]} | {_pct(r['curation_accuracy'])} | {_paper('curation_accuracy', m)} | "
                     f"{_pct(r['success_rate'])} | {_paper('success_rate', m)} |")
    lines += ["| Flow Retrieval | not run (needs images) | 56.9 ± 0.2 | — | 76.0 |", "",
              "Curation accuracy is the share of the kept state-action pairs that come from successful demos (the "
              "pair-wise methods keep pairs, the others whole demos). Observations are the simulator's low-dimensional "
              "state, not the paper's images; each policy trains for --train-steps gradient steps (the paper: 1,000 "
              "epochs). QoQ's row scores the policy's default layers"
              + (" (the transformer's blocks, final LayerNorm and head; the paper's choice, the blocks alone, is a row "
                 "of the layer ablation)" if cfg.get("policy") == "transformer" else "") + ".", ""]
    oracle = results["methods"].get("oracle", {}).get("success_rate", {}).get("mean")
    if oracle is not None and oracle == oracle and oracle < UNDERTRAINED:
        lines += [f"**Too small to compare success rates:** the oracle's policy, trained on the successful demos "
                  f"alone, succeeds in {100 * oracle:.0f} % of its rollouts (under {100 * UNDERTRAINED:.0f} %): the "
                  "policies are undertrained at this size, so their success rates say more about training than "
                  "about curation, and curation accuracy is the column to read. More --train-steps, --pairs and "
                  "--rollouts make the success rates count.", ""]
    if "oracle" in results["methods"]:
        lines += ["The oracle is a reference, not a method: it keeps the training demos the simulator labels successful, "
                  f"which no method sees (all {results['n_successful_train_trajectories']} of them, or a random "
                  f"{results['budget']} when there are more than the budget); its success rate is what curation "
                  "without mistakes gives the same policy and training.", ""]
    lines += [*_pooled_table(results), *_failed_kept_table(results),
              "Behavior Retrieval here is its retrieval step (Du et al., 2023): a VAE over the state-action pairs of "
              "the training and validation demos, each training pair scored by its latent distance to the nearest "
              "validation pair, the closest pairs kept; its policy trains on those pairs alone (no co-training on "
              "the validation demos, as QoQ's policies).", "",
              "## Kendall's W of trajectory rankings across seeds", "",
              "| Method | W | Paper (its multi-object real-robot experiment, not Can) |", "|---|---|---|"]
    for m, w in results["kendall_w"].items():
        p = PAPER["kendall_w"].get(m)
        w_text = "— (one seed)" if w is None or w != w else f"{w:.3f}"  # (NaN, or null read back from results.json)
        lines.append(f"| {LABEL[m]} | {w_text} | {p if p is not None else '—'} |")
    ab = results.get("ablations", {})
    if ab:
        lines += ["", "## Ablations (seed 0)", "", "| Variant | Curation accuracy | Success rate |", "|---|---|---|"]
        q = results["methods"]["qoq"]
        if q["success_rate"]["values"]:  # (an empty line here ended the markdown table)
            lines.append(f"| QoQ: max influence, trajectory-wise | {100 * q['curation_accuracy']['values'][0]:.1f} | "
                         f"{100 * q['success_rate']['values'][0]:.1f} |")
        mi = results["methods"]["mean_influence"]
        if mi["success_rate"]["values"]:
            lines.append(f"| mean influence | {100 * mi['curation_accuracy']['values'][0]:.1f} | "
                         f"{100 * mi['success_rate']['values'][0]:.1f} |")
        pw = ab.get("pairwise", {})
        if pw.get("curation_accuracy"):
            sr = f"{100 * pw['success_rate'][0]:.1f}" if pw.get("success_rate") else "—"
            lines.append(f"| pair-wise selection (grasp-and-move validation, as QoQ) | "
                         f"{100 * pw['curation_accuracy'][0]:.1f} | {sr} |")
        pwf = ab.get("pairwise_full_validation")
        if pwf:
            sr = f"{100 * pwf['success_rate']:.1f}" if "success_rate" in pwf else "—"
            lines.append(f"| pair-wise selection (whole validation demos, as Behavior Retrieval) | "
                         f"{100 * pwf['curation_accuracy']:.1f} | {sr} |")
        rv = ab.get("rollout_validation", {})
        if "curation_accuracy" in rv:
            sr = f"{100 * rv['success_rate']:.1f}" if "success_rate" in rv else "—"
            lines.append(f"| rollouts as validation ({rv['n_success_rollouts']} succ. +, {rv['n_failed_rollouts']} "
                         f"failed −, the all-data policy's {100 * rv['all_data_success_rate']:.1f} % on their initialisations) | "
                         f"{100 * rv['curation_accuracy']:.1f} | {sr} |")
        elif rv.get("note"):  # (the row was left out without a word)
            lines.append(f"| rollouts as validation: not run ({rv['note']}) | — | — |")
        if "layers" in ab:
            lines += ["", "| Gradient layers | parameters | Curation accuracy |", "|---|---|---|"]
            lines += [f"| {k} | {v['n_params']:,} | {100 * v['curation_accuracy']:.1f} |" for k, v in ab["layers"].items()]
        if "proj_dim" in ab:
            lines += ["", "| OPORP k | dim | Curation accuracy | seconds |", "|---|---|---|---|"]
            lines += [f"| {k} | {v['dim']:,} | {100 * v['curation_accuracy']:.1f} | {v['seconds']:.0f} |"
                      for k, v in ab["proj_dim"].items()]
        if "budget_sweep" in ab:
            meths = list(next(iter(ab["budget_sweep"].values())))
            lines += ["", "Curation accuracy (%) by budget N (fractions of the default N that round to the same N "
                      "are shown once):", "",
                      "| Budget N | " + " | ".join(LABEL.get(m, m) for m in meths) + " |",
                      "|---" * (len(meths) + 1) + "|"]
            lines += [f"| {n} | " + " | ".join(f"{100 * v[m]:.1f}" for m in meths) + " |"
                      for n, v in ab["budget_sweep"].items()]
    t = results["timings_s"]
    lines += ["", "## Wall time", "", ", ".join(f"{k} {v:.0f} s" for k, v in t.items())]
    if results.get("resumed"):  # (their wall time was spent by the earlier run)
        r = results["resumed"]
        lines += ["", f"Seed{'s' if len(r['seeds']) > 1 else ''} {', '.join(map(str, r['seeds']))} "
                      f"came from an earlier run of the same settings, data and code in this folder (progress/) "
                      f"({', '.join(f'{k} {v:.0f} s' for k, v in r['timings_s'].items())} then)."]
    lines += ["",
              "Plots: " + ", ".join(f"[{name}](plots/{name})" for name in written)]
    (out / "results.md").write_text("\n".join(x for x in lines if x is not None) + "\n")


def _plots(plots: Path, results: dict, train: Sequence[Trajectory], dump: dict) -> list[str]:
    """Write the plots; the names of those written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ms = list(results["methods"])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.6))
    for a, key, title in ((ax[0], "success_rate", "Policy success rate"), (ax[1], "curation_accuracy", "Curation accuracy")):
        means = [100 * results["methods"][m][key]["mean"] for m in ms]
        stds = [100 * results["methods"][m][key]["std"] for m in ms]
        a.bar([LABEL[m] for m in ms], means, yerr=stds, capsize=4, color=[COLOR.get(m, "C9") for m in ms])
        paper = [(i, PAPER[key][m][0]) for i, m in enumerate(ms) if PAPER[key].get(m) is not None]
        if paper:  # (the paper's numbers beside ours, as results.md's table has them)
            a.scatter(*zip(*paper), marker="_", s=500, linewidths=2.5, color="k", zorder=3, label="paper")
            a.legend(fontsize="small", loc="upper left")
        a.set_ylim(0, 105)
        a.set_ylabel("%")
        a.set_title(f"{title} (mean ± population std, {len(results['seeds'])} seeds)", fontsize="medium")
        a.set_xticks(range(len(ms)), [LABEL[m] for m in ms], rotation=30, ha="right")  # (20°: labels overlapped)
    fig.tight_layout()
    fig.savefig(plots / "success_and_accuracy.png", dpi=110)
    plt.close(fig)
    written = ["success_and_accuracy.png"]

    sweep = results.get("ablations", {}).get("budget_sweep")
    if sweep:
        fig, a = plt.subplots(figsize=(8, 4))
        ns = [int(n) for n in sweep]
        for m in next(iter(sweep.values())):
            a.plot(ns, [100 * sweep[n][m] for n in sweep], marker="o", label=LABEL.get(m, m), color=COLOR.get(m))
        a.axvline(results["budget"], color="k", ls=":", label=f"the run's budget N = {results['budget']}")
        a.set_title("Curation accuracy by budget (seed 0)")
        a.set_xlabel("curation budget N (trajectories)")
        a.set_ylabel("curation accuracy (%)")
        a.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))  # (beside: it covered QoQ's line)
        fig.tight_layout()
        fig.savefig(plots / "accuracy_vs_budget.png", dpi=110)
        plt.close(fig)
        written.append("accuracy_vs_budget.png")

    if dump:
        written += score_plots(plots, train, dump["pair_scores"], budget=results["budget"],
                               modes=_recorded_modes(plots.parent))
    return written


def _recorded_modes(out: Path) -> dict[str, str]:
    """Each training demo's recorded mode (``good``, ``toss``, ...), from the run's ``data/stats.json``."""
    try:
        meta = json.loads((out / "data" / "stats.json").read_text())["trajectory_meta"]["train"]
        return {t: str(m["mode"]) for t, m in meta.items() if isinstance(m, dict) and "mode" in m}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def score_plots(plots: Path, train: Sequence[Trajectory], pair_scores: np.ndarray, n_curves: int = 4,
                budget: int | None = None, modes: dict[str, str] | None = None) -> list[str]:
    """Histogram of trajectory scores (good vs bad, the cut at ``budget``: default, the paper's) and
    per-step score curves of a few of each; the names of the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ranking = Engine.ranking(train, pair_scores, budget)  # (without it the cut was the default N's, not the run's)
    labels = {t.trajectory_id: t.success for t in train}
    good = [r.score for r in ranking if labels[r.trajectory_id]]
    bad = [r.score for r in ranking if not labels[r.trajectory_id]]
    fig, a = plt.subplots(figsize=(6, 4))
    bins = np.linspace(min(good + bad), max(good + bad), 30)
    a.hist(good, bins, alpha=0.6, label=f"successful ({len(good)})", color="C2")
    a.hist(bad, bins, alpha=0.6, label=f"failed ({len(bad)})", color="C3")
    cut = [r.score for r in ranking if r.selected]
    if cut:
        a.axvline(min(cut), color="k", ls=":", label=f"top-N cut (N = {len(cut)})")
    a.set_xlabel("trajectory QoQ score (mean of pair scores)")
    a.set_ylabel("trajectories")
    a.legend()
    fig.tight_layout()
    fig.savefig(plots / "score_distribution.png", dpi=110)
    plt.close(fig)

    per = dict(zip([t.trajectory_id for t in train], split_by_trajectory(pair_scores, [len(t) for t in train])))
    fig, a = plt.subplots(figsize=(7, 4))
    styles = ["-", "--", ":", "-."]
    for ok, color in ((True, "C2"), (False, "C3")):
        picked = _curves(train, ok, n_curves, modes or {})
        shown = list(dict.fromkeys(m for _, m in picked))
        for tid, mode in picked:
            s = per[tid]
            first = next(t for t, m in picked if m == mode) == tid
            name = "successful" if ok else f"failed: {mode}" if mode else "failed"
            ls = "-" if ok else styles[shown.index(mode) % len(styles)]
            a.plot(np.cumsum(s) / np.arange(1, len(s) + 1), color=color, alpha=0.8, ls=ls,
                   label=name if first else None)
            a.plot(s, color=color, alpha=0.15, ls=ls)
    a.set_xlabel("step")
    a.set_ylabel("pair score (faint) / running mean")
    a.set_title("Per-step QoQ scores of a few trajectories")
    a.legend()
    fig.tight_layout()
    fig.savefig(plots / "score_curves.png", dpi=110)
    plt.close(fig)
    return ["score_distribution.png", "score_curves.png"]


def _curves(train: Sequence[Trajectory], ok: bool, n: int, modes: dict[str, str]) -> list[tuple[str, str | None]]:
    """Up to ``n`` (trajectory id, failure mode) of the demos labelled ``ok``, the recorded modes taken in turn
    (the first ``n`` in store order could all be of one mode, unnamed: the eval walkthrough)."""
    by_mode: dict[str | None, list[str]] = {}
    for t in train:
        if bool(t.success) == ok:
            mode = modes.get(t.trajectory_id)
            by_mode.setdefault(None if ok or mode == "good" else mode, []).append(t.trajectory_id)
    out: list[tuple[str, str | None]] = []
    while len(out) < n and any(by_mode.values()):
        for mode, ids in by_mode.items():
            if ids and len(out) < n:
                out.append((ids.pop(0), mode))
    return out


def _mix_text(mix, modes: dict | None = None) -> str:
    """``[["toss", 0.6], ...]`` (as results.json holds it; absent in runs before it was recorded: the default)
    asked for, and with ``modes`` (stats.json's per-mode counts) how many bad demos of each were recorded:
    at a few pairs the rounding may leave a mode none (``--pairs 2`` of 60/20/20: two tosses)."""
    from .paired import BAD_MODE_MIX

    mix = mix or BAD_MODE_MIX
    text = ", ".join(f"{m} {100 * float(f):.0f} %" for m, f in mix)
    if not isinstance(modes, dict):
        return text
    bad = {m: int(v.get("count", 0)) for m, v in modes.items() if m != "good" and isinstance(v, dict)}
    counts = ", ".join(f"{m} {bad.get(m, 0)}" for m in [m for m, _ in mix] + sorted(set(bad) - {m for m, _ in mix}))
    return f"{text} asked; recorded bad demos: {counts}"
