"""``qoq eval paper``: the paper's simulation experiment (Sections V-A/B; rollouts as validation, V-D; ablations, V-E) on
the Can-paired replica -- curation accuracy and downstream success of QoQ vs baselines, over
seeds, with ablations -- written to ``results.json``, ``results.md`` and PNG plots."""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from qoq.indexer.config import ProjectorConfig
from qoq.indexer.engine import Engine
from qoq.indexer.policies import build, save_checkpoint
from qoq.indexer.scoring import default_budget
from qoq.indexer.files import read_json, write_json_atomic
from qoq.indexer.storage import read_zarr
from qoq.indexer.train import TrainConfig, train_policy
from qoq.indexer.trajectory import Trajectory

from . import progress as seed_files
from .behavior_retrieval import behavior_retrieval_scores
from .curation import Curated, by_pair, by_trajectory, oracle_trajectories, pair_budget, random_trajectories
from .metrics import failed_kept_by_mode, kendalls_w, mean_std, pooled_success
from .paired import STORES, check_paired_dir, with_context, write_paired
from .paper_config import (ABLATION_LAYERS, DIAGNOSIS, METHODS, PAPER_MARKER, RANKED, ROLLOUT_SEED_OFFSET,  # noqa: F401
                           PaperConfig, check_paper_out, stats_differ)

log = logging.getLogger(__name__)
@dataclass
class Runner:
    cfg: PaperConfig
    out: Path
    progress: bool = True
    timings: dict = field(default_factory=dict)
    resume: bool = True  # take the seeds an interrupted run in this folder finished (eval/progress.py)

    def __post_init__(self) -> None:
        self.cfg.check_policy()
        self.out = Path(self.out)
        for sub in ("data", "checkpoints", "plots"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        self._env = None
        self._pool = None

    # ---- pieces ----------------------------------------------------------------------------
    @property
    def env(self):
        if self._env is None:
            from .env import make_env

            self._env = make_env(self.cfg.task)
        return self._env

    def data(self) -> tuple[list[Trajectory], list[Trajectory], list[Trajectory], dict]:
        d = self.out / "data"
        stats_path = d / "stats.json"
        fresh = True
        if stats_path.exists():
            stats = read_json(stats_path, "dataset stats")
            # (a clone of a committed run holds its stats.json, not its stores: .gitignore)
            fresh = stats_differ(stats, self.cfg) or not all((d / name).is_dir() for name in STORES)
            if not fresh:  # (recordings before a validation demo that failed was left out kept it as a positive)
                full = read_zarr(d / "validation.zarr")
                failed = [t.trajectory_id for t in full if t.success is False]
                if failed:
                    log.warning("%s: validation demo%s %s failed (recorded before failed ones were left out of the "
                                "positive set): recording the demos again", d, "s" if len(failed) > 1 else "",
                                ", ".join(failed))
                    fresh = True
        if not fresh:
            log.info("reusing the demos recorded in %s (its stats.json matches --pairs, --validation, the seed and the "
                     "failure mix)", d)
        elif stats_path.exists():
            log.info("recording the demos again: those in %s are of other settings, incomplete or out of date", d)
        if fresh:  # results of another recording go first: a rerun stopped now must not leave them beside it
            check_paired_dir(d)  # (what write_paired will replace, checked before anything goes)
            for name in ("results.json", "results.md", *DIAGNOSIS):
                (self.out / name).unlink(missing_ok=True)
            for png in (self.out / "plots").glob("*.png"):  # (an interrupted re-recording left the old run's)
                png.unlink()
            seed_files.clear(self.out)  # (seeds of the old recording)
            stats = write_paired(d, self.cfg.pairs, self.cfg.n_validation, self.cfg.data_seed, self.progress, self.env,
                                 failure_mix=self.cfg.failure_mix)
            full = read_zarr(d / "validation.zarr")
        return read_zarr(d / "train.zarr"), full, with_context(read_zarr(d / "validation_grasp_move.zarr"), full), stats

    def train(self, trajs: Sequence[Trajectory], tag: str, seed: int, masks: Sequence[np.ndarray] | None = None) -> Path:
        policy = build(self.cfg.policy, seed=seed, **self.cfg.policy_kwargs())
        tc = TrainConfig(steps=self.cfg.train_steps, batch_size=self.cfg.batch_size, lr=self.cfg.lr, seed=seed)
        res = train_policy(policy, trajs, tc, progress=self.progress, pair_masks=masks, desc=f"train {tag} (seed {seed})")
        path = self.out / "checkpoints" / f"{tag}_seed{seed}.pt"
        save_checkpoint(policy, path, {"tag": tag, "seed": seed, "first_loss": res.first, "last_loss": res.last,
                                       "training_id": self.cfg.training_id()})
        return path

    def rollout_seeds(self, seed: int, validation: bool = False) -> list[int]:
        """The evaluation initialisations of ``seed`` (every method is rolled out from the same ones), or
        with ``validation`` those of the rollouts recorded as a validation set: another range, so that a
        policy curated from rollouts is never evaluated on the episodes that chose its data."""
        from .paired import SEED_STRIDE

        base = self.cfg.data_seed * SEED_STRIDE + ROLLOUT_SEED_OFFSET + seed * 100_000 + (50_000 if validation else 0)
        return [base + i for i in range(self.cfg.rollouts)]

    def success(self, ckpt: Path, seed: int, record: bool = False, validation: bool = False):
        seeds = self.rollout_seeds(seed, validation)
        if self.cfg.rollout_workers > 1:
            if self._pool is None:
                from .rollout import RolloutPool

                self._pool = RolloutPool(self.cfg.rollout_workers, self.cfg.task)
            return self._pool.run(str(ckpt), seeds, self.cfg.rollout_horizon, record, self.progress,
                                  desc=f"rollouts {ckpt.stem}")
        from qoq.indexer.policies import load_checkpoint

        from .rollout import rollout

        return rollout(load_checkpoint(ckpt), self.env, seeds, progress=self.progress, record=record,
                       horizon=self.cfg.rollout_horizon, desc=f"rollouts {ckpt.stem}")

    def engine(self, ckpt: Path, validation: Sequence[Trajectory], layers: Sequence[str] | None = None,
               proj_dim: int | None | str = "default", negative: Sequence[Trajectory] = (), seed: int = 0) -> Engine:
        """An index of ``validation`` for the policy at ``ckpt``; its OPORP projection seeded by the run's
        ``seed`` (every seed had projection 0, so the seeds' spread left out the projection's)."""
        k = self.cfg.proj_dim if proj_dim == "default" else proj_dim
        eng = Engine.create(self.cfg.policy, ckpt, list(layers) if layers else None, ProjectorConfig(k, seed),
                            k_over_d_ok=True)  # (the layer ablation's small layer sets at the run's k)
        eng.add_validation(validation, progress=self.progress)
        if negative:
            eng.add_validation(negative, "negative", progress=self.progress)
        return eng

    def _drop_other_diagnosis(self) -> None:
        """``qoq eval diagnose``'s files describe the checkpoints of the run before: a run that trains others
        (another training_id) removes them (they stayed beside the new results, their training_id unshown)."""
        before = self.out / "results.json"
        try:
            same = json.loads(before.read_text()).get("training_id") == self.cfg.training_id()
        except (OSError, ValueError, AttributeError):
            same = False
        if not same:
            for name in DIAGNOSIS:
                (self.out / name).unlink(missing_ok=True)

    def _tick(self, name: str, t0: float) -> None:
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0

    # ---- the experiment -------------------------------------------------------------------------
    def close(self, abort: bool = False) -> None:
        """Stop the rollout worker processes, if any were started (``abort``: without waiting for their work)."""
        if self._pool is not None:
            self._pool.close(abort)
            self._pool = None

    def run(self) -> dict:
        try:
            return self._run()
        except BaseException:
            self.close(abort=True)
            raise
        finally:
            self.close()

    def _run(self) -> dict:
        t_start = time.perf_counter()
        cfg = self.cfg
        self._drop_other_diagnosis()
        t0 = time.perf_counter()
        train, val_full, val_gm, data_stats = self.data()
        self._tick("data", t0)
        labels = {t.trajectory_id: bool(t.success) for t in train}
        if cfg.budget is not None and not 1 <= cfg.budget <= len(train):
            raise ValueError(f"budget {cfg.budget} is not between 1 and the {len(train)} training trajectories")
        budget = cfg.budget or default_budget(len(train), [t.success for t in train])
        n_pair_budget = pair_budget(train, budget)
        acc: dict[str, list[float]] = {m: [] for m in METHODS}
        succ: dict[str, list[float]] = {m: [] for m in METHODS}
        rankings: dict[str, list[dict[str, float]]] = {m: [] for m in RANKED}
        ablations: dict = {"pairwise": {"curation_accuracy": [], "success_rate": []}}
        per_seed: list[dict] = []
        score_dump: dict = {}
        n_gradient_params = None
        key = seed_files.resume_key(cfg, self.out / "data" / "stats.json") if self.resume else ""
        done = seed_files.load(self.out, key, cfg.seeds) if self.resume else {}
        for seed in range(cfg.seeds):
            r = done.get(seed)
            if r is None:
                r = self._seed(seed, train, val_full, val_gm, labels, budget, n_pair_budget)
                if self.resume:
                    seed_files.save(self.out, key, r)
            for m in METHODS:
                acc[m].append(r.record["curation_accuracy"][m])
                succ[m].append(r.record["success_rate"][m])
            for m in RANKED:
                rankings[m].append(r.rankings[m])
            per_seed.append(r.record)
            if seed == 0:
                score_dump, n_gradient_params, ablations = r.score_dump, r.n_gradient_params, r.ablations
        results = {
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
            "training_id": cfg.training_id(),
            "seeds": list(range(cfg.seeds)),
            "budget": budget, "pair_budget": n_pair_budget,
            "data": {k: v for k, v in data_stats.items() if k != "trajectory_meta"},
            "n_train_trajectories": len(train), "n_train_pairs": sum(len(t) for t in train),
            "n_successful_train_trajectories": int(sum(labels.values())),
            "n_gradient_params": n_gradient_params,
            "methods": {m: {"curation_accuracy": mean_std(acc[m]), "success_rate": mean_std(succ[m])} for m in METHODS},
            "kendall_w": {m: kendalls_w(r) for m, r in rankings.items()},
            "pooled_success": pooled_success(per_seed, METHODS),
            "failed_kept_by_mode": failed_kept_by_mode(per_seed, data_stats.get("trajectory_meta", {}).get("train", {}),
                                                       labels),
            "ablations": ablations,
            "per_seed": per_seed,
            "timings_s": {**self.timings, "total": time.perf_counter() - t_start},
            "provenance": seed_files.provenance(),
        }
        if done:  # (seeds of an earlier run, interrupted or not: their wall time was spent then)
            results["resumed"] = {"seeds": sorted(done), "timings_s": {
                k: sum(r.timings.get(k, 0.0) for r in done.values()) for k in sorted({k for r in done.values() for k in r.timings})}}
        (self.out / "results.md").unlink(missing_ok=True)  # (a stop between the two left the old one beside it)
        write_json_atomic(self.out / "results.json", results)
        from .report import write_report

        write_report(self.out, results, train, score_dump)
        seed_files.clear(self.out, key or None)
        return results

    def _seed(self, seed: int, train: list[Trajectory], val_full: list[Trajectory], val_gm: list[Trajectory],
              labels: dict[str, bool], budget: int, n_pair_budget: int) -> seed_files.SeedResult:
        """Train on all data, score, curate by every method, train on each curation and roll it out; seed 0
        also runs the ablations."""
        cfg, before = self.cfg, dict(self.timings)
        log.info("seed %d (seeds 0..%d): training on all data, then %d curated sets, each trained and rolled out", seed,
                 self.cfg.seeds - 1, len([m for m in METHODS if m != "all_data"]))
        t0 = time.perf_counter()
        ckpt = self.train(train, "all_data", seed)
        self._tick("train", t0)
        t0 = time.perf_counter()
        eng = self.engine(ckpt, val_gm, seed=seed)
        scores = eng.score(train, ("max", "mean"), progress=self.progress)
        self._tick("score", t0)
        t0 = time.perf_counter()
        br = behavior_retrieval_scores(train, val_full, seed=seed, steps=cfg.br_steps, progress=self.progress)
        self._tick("behavior_retrieval", t0)
        curated: dict[str, Curated] = {}
        curated["qoq"], rankings_q = by_trajectory("qoq", train, scores["max"], budget)
        curated["mean_influence"], rankings_m = by_trajectory("mean_influence", train, scores["mean"], budget)
        curated["behavior_retrieval"] = by_pair("behavior_retrieval", train, br, n_pair_budget)
        curated["random"] = random_trajectories(train, budget, seed)
        curated["all_data"] = Curated("all_data", list(train))
        curated["oracle"] = oracle_trajectories(train, labels, budget, seed)
        rankings = {"qoq": rankings_q, "mean_influence": rankings_m,
                    "behavior_retrieval": {r.trajectory_id: r.score for r in Engine.ranking(train, br, budget)}}
        acc = {m: c.accuracy(labels) for m, c in curated.items()}
        log.info("seed %d curation accuracy: %s", seed, {m: round(acc[m], 4) for m in METHODS})
        record = {"seed": seed, "curation_accuracy": {m: acc[m] for m in METHODS}, "success_rate": {},
                  "kept_pairs": {m: curated[m].pairs_per_trajectory() for m in METHODS if m != "all_data"}}
        for m in METHODS:
            if not curated[m].trajectories:  # (the oracle, with no successful training demo: nothing to train on)
                log.warning("seed %d: %s keeps no demo; its policy is not trained", seed, m)
                (self.out / "checkpoints" / f"{m}_seed{seed}.pt").unlink(missing_ok=True)  # (an earlier run's)
                record["success_rate"][m] = float("nan")
                record.setdefault("episodes", {"init_seeds": self.rollout_seeds(seed)})[m] = []
                continue
            t0 = time.perf_counter()
            c_ckpt = ckpt if m == "all_data" else self.train(curated[m].trajectories, m, seed, curated[m].pair_masks)
            self._tick("train", t0)
            t0 = time.perf_counter()
            res = self.success(c_ckpt, seed)
            self._tick("rollouts", t0)
            record["success_rate"][m] = res.success_rate
            # per episode, from the same initialisations for every method: a paired test can be run
            record.setdefault("episodes", {"init_seeds": list(res.init_seeds)})[m] = [bool(x) for x in res.success]
        log.info("seed %d success rate: %s", seed,  # (the whole record, kilobytes a line, is in progress/)
                 {m: round(v, 3) for m, v in record["success_rate"].items()})
        out = seed_files.SeedResult(seed, record, rankings, {})
        if seed == 0:
            t0 = time.perf_counter()
            log.info("seed 0: ablations (rollouts as validation, pair-wise selection, layers, k, budget sweep%s)",
                     ", each trained and rolled out" if self.cfg.ablation_success else "")
            # rollouts as validation: the all-data policy's own episodes, from initialisations that no
            # method is evaluated on
            val_rollouts = self.success(ckpt, seed, record=True, validation=True)
            out.ablations = self.ablations(train, val_gm, val_full, labels, budget, n_pair_budget, ckpt, scores,
                                           br, val_rollouts, seed)
            self._tick("ablations", t0)
            out.score_dump = {"pair_scores": scores["max"], "br": br}
            out.n_gradient_params = eng.featurizer.n_params
        out.timings = {k: v - before.get(k, 0.0) for k, v in self.timings.items() if v != before.get(k, 0.0)}
        return out

    def ablations(self, train, val_gm, val_full, labels, budget, n_pair_budget, ckpt, scores, br, all_rollouts,
                  seed) -> dict:
        cfg = self.cfg
        out: dict = {}
        # max vs mean influence is the qoq / mean_influence pair of methods; trajectory- vs pair-wise:
        pw = by_pair("qoq_pairwise", train, scores["max"], n_pair_budget)
        out["pairwise"] = {"curation_accuracy": [pw.accuracy(labels)], "success_rate": [], "seed": seed}
        # ... scored against QoQ's grasp-and-move validation, whose pairs hold no reaching: pair-wise the reach
        # pairs then rank low and few are kept (the paper gives pair-wise Behavior Retrieval the whole demos
        # for that reason), so its policy's success measures that as much as pair-wise selection. The same
        # selection against the whole validation demos is trained and rolled out too:
        full = self.engine(ckpt, val_full, seed=seed).score(train, progress=self.progress)["max"]
        pwf = by_pair("qoq_pairwise_full", train, full, n_pair_budget)
        out["pairwise_full_validation"] = {"curation_accuracy": pwf.accuracy(labels), "seed": seed}
        if cfg.ablation_success:
            out["pairwise"]["success_rate"].append(self.success(self.train(pw.trajectories, "qoq_pairwise", seed, pw.pair_masks), seed).success_rate)
            out["pairwise_full_validation"]["success_rate"] = self.success(
                self.train(pwf.trajectories, "qoq_pairwise_full", seed, pwf.pair_masks), seed).success_rate
        # curation budget sweep (curation accuracy; QoQ vs Behavior Retrieval vs random)
        sweep = {}
        for frac in cfg.budget_fractions:
            n = max(1, min(len(train), int(round(frac * budget))))
            sweep[n] = {"qoq": by_trajectory("qoq", train, scores["max"], n)[0].accuracy(labels),
                        "mean_influence": by_trajectory("mi", train, scores["mean"], n)[0].accuracy(labels),
                        "behavior_retrieval": by_pair("br", train, br, pair_budget(train, n)).accuracy(labels),
                        "random": random_trajectories(train, n, seed).accuracy(labels)}
        out["budget_sweep"] = sweep
        # gradient layers
        layers = {}
        for name, pats in (cfg.ablation_layers if cfg.ablation_layers is not None else ABLATION_LAYERS[cfg.policy]):
            e = self.engine(ckpt, val_gm, pats or None, seed=seed)
            s = e.score(train, progress=self.progress)["max"]
            layers[name] = {"curation_accuracy": by_trajectory("qoq", train, s, budget)[0].accuracy(labels),
                            "n_params": e.featurizer.n_params, "patterns": list(pats) or list(e.featurizer.config.layers)}
        out["layers"] = layers
        # OPORP k
        ks = {}
        for k in cfg.ablation_ks:
            t0 = time.perf_counter()
            e = self.engine(ckpt, val_gm, proj_dim=k, seed=seed)
            s = e.score(train, progress=self.progress)["max"]
            ks["exact" if k is None else str(k)] = {"curation_accuracy": by_trajectory("qoq", train, s, budget)[0].accuracy(labels),
                                                    "dim": e.featurizer.dim, "seconds": time.perf_counter() - t0}
        out["proj_dim"] = ks
        # rollouts as validation: successes positive, failures negative (size-weighted)
        ok = [t for t in all_rollouts.trajectories if t.success]
        bad = [t for t in all_rollouts.trajectories if not t.success]
        rv: dict = {"n_success_rollouts": len(ok), "n_failed_rollouts": len(bad),
                    "all_data_success_rate": all_rollouts.success_rate}
        if ok:
            e = self.engine(ckpt, ok, negative=bad, seed=seed)
            s = e.score(train, progress=self.progress)["max"]
            c, _ = by_trajectory("qoq_rollout_val", train, s, budget)
            rv["curation_accuracy"] = c.accuracy(labels)
            if cfg.ablation_success:
                rv["success_rate"] = self.success(self.train(c.trajectories, "qoq_rollout_val", seed), seed).success_rate
        else:
            rv["note"] = "no successful rollout to use as positive validation"
        out["rollout_validation"] = rv
        return out
