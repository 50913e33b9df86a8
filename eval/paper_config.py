"""What a ``qoq eval paper`` run is: its settings (:class:`PaperConfig`, the key its recorded data and resumed
seeds are checked against), the methods and ablation layers it compares, and the folders it may write into."""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

from qoq.indexer.errors import InvalidInput
from qoq.indexer.featurize import gradient_params
from qoq.indexer.policies import build

from .env import policy_kwargs
from .folders import check_own_folder, mark_folder
from .paired import BAD_MODE_MIX, format_failure_mix, parse_failure_mix

ROLLOUT_SEED_OFFSET = 3_000_000  # rollout initialisations: disjoint from training and validation demos
DIAGNOSIS = ("diagnosis.md", "diagnosis.json", "plots/score_by_phase.png")  # qoq eval diagnose's files
# "oracle" is a reference, not a method: the successful demos by the simulator's labels (eval/curation.py)
METHODS = ("qoq", "mean_influence", "behavior_retrieval", "random", "all_data", "oracle")
RANKED = ("qoq", "mean_influence", "behavior_retrieval")  # the methods whose rankings Kendall's W compares


# The gradient-layer ablation per built-in policy: (name, parameter patterns; () = the policy's default layers).
ABLATION_LAYERS = {
    "transformer": (("blocks.0", ("blocks.0.*",)), ("blocks.1", ("blocks.1.*",)),
                    ("blocks (the paper's)", ("blocks.*",)), ("head", ("ln_f.*", "head.*")),
                    ("default (blocks+head)", ()), ("all", ("*",))),
    "mlp": (("encoder", ("encoder.*",)), ("trunk", ("trunk.*",)), ("head", ("head.*",)), ("default", ()), ("all", ("*",))),
    "flow": (("observation encoder", ("encoder.*",)), ("action head", ("action_head.*",)), ("default", ()),
             ("all", ("*",))),
}


@dataclass(frozen=True)
class PaperConfig:
    task: str = "can"
    pairs: int = 100
    n_validation: int = 10
    seeds: int = 3
    rollouts: int = 50
    rollout_horizon: int = 250  # steps; scripted successes take 106-166
    rollout_workers: int = 2  # processes, each with its own simulator
    data_seed: int = 0
    policy: str = "transformer"
    width: int = 128
    history: int = 4
    train_steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    proj_dim: int | None = 8192
    br_steps: int = 3000
    budget: int | None = None  # default: number of successful training trajectories
    ablation_ks: tuple = (1024, 4096, 8192, 32768, None)
    ablation_layers: tuple | None = None  # (name, patterns) pairs; None: ABLATION_LAYERS of the policy
    budget_fractions: tuple = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
    ablation_success: bool = True  # train + roll out the pair-wise and rollout-as-validation policies
    failure_mix: tuple = BAD_MODE_MIX  # share of each failure mode among the bad demos

    # what does not change a trained checkpoint (diagnose checks the budget of its re-trained variants itself)
    NOT_IN_TRAINING_ID = ("seeds", "rollout_workers", "ablation_ks", "ablation_layers", "budget_fractions",
                          "ablation_success", "budget")

    def training_id(self) -> str:
        """Names the settings a policy of this run is trained and evaluated under: recorded in its
        checkpoints and results.json, so ``diagnose`` can tell a leftover of an earlier run in the folder."""
        d = {k: v for k, v in asdict(self).items() if k not in self.NOT_IN_TRAINING_ID}
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=list).encode()).hexdigest()[:16]

    def policy_kwargs(self) -> dict:
        return policy_kwargs(self.policy, self.width, self.history)

    def check_policy(self) -> int:
        """A policy shape that cannot be built (``--width 18``: not a multiple of the transformer's 4 heads) is
        refused before anything is recorded or the run's folder is touched, as ``qoq demo`` refuses it. Returns
        the gradient size of its default layers (what ``proj_dim`` and the k ablation project)."""
        return gradient_params(build(self.policy, seed=0, **self.policy_kwargs()))


def stats_differ(stats: dict, cfg: PaperConfig) -> bool:
    """Whether a recorded dataset's stats.json differs from what ``cfg`` asks for (then it is re-recorded).
    Stats written before n_pairs / failure_mix were recorded count as n_train / 2 and the default mix."""
    return not (stats.get("n_pairs", stats.get("n_train", -2) // 2) == cfg.pairs
                and stats.get("n_validation") == cfg.n_validation and stats.get("seed") == cfg.data_seed
                and _same_mix(stats.get("failure_mix", format_failure_mix(BAD_MODE_MIX)), cfg.failure_mix))


def _same_mix(recorded: object, mix: tuple) -> bool:
    """Whether a stats file's mix records what ``mix`` does: modes of share 0 get no demos, so
    ``toss=1,drop=0`` and ``toss`` are one recording (it was recorded again); the order of the others counts
    (:func:`~qoq.eval.paired.bad_modes` shuffles the list they make)."""
    try:
        was = parse_failure_mix(recorded) if isinstance(recorded, str) else None
    except ValueError:
        was = None
    a = [(m, f) for m, f in was or () if f > 0]
    b = [(m, float(f)) for m, f in mix if float(f) > 0]
    return (was is not None and [m for m, _ in a] == [m for m, _ in b]  # (shares to 1e-5: stats kept 6 digits once)
            and all(abs(x - y) <= 1e-5 for (_, x), (_, y) in zip(a, b)))


PAPER_MARKER = "qoq_paper.json"  # in every folder qoq eval paper writes: a rerun there may replace its outputs


def check_paper_out(out: Path) -> None:
    """``--out`` is absent, empty, or a folder ``qoq eval paper`` wrote (its :data:`PAPER_MARKER`, or from
    before the marker a paper run's results.json or recording's data/stats.json); anything else is refused
    (a user's results.md and plots were replaced, a user's data/stats.json deleted). Marks the folder."""
    check_own_folder(out, PAPER_MARKER, "qoq eval paper", _paper_folder,
                     " (a run's results.json or data/stats.json also count; delete a run stopped before it "
                     "recorded its demos)")
    mark_folder(out, PAPER_MARKER, "qoq.paper_folder")


def _paper_folder(out: Path) -> bool:
    from .paired import check_stats_replaceable

    try:
        results = json.loads((out / "results.json").read_text())
        if isinstance(results, dict) and "training_id" in results and "methods" in results:
            return True
    except (OSError, ValueError):
        pass
    subs = ("data", "checkpoints", "plots")  # (what a run makes first: one stopped before its demos were recorded)
    if all(p.name in subs and p.is_dir() and not [q for q in p.iterdir() if not q.name.startswith(".")]
           for p in out.iterdir()):
        return True
    if not (out / "data" / "stats.json").is_file():
        return False
    try:
        check_stats_replaceable(out / "data" / "stats.json")
    except InvalidInput:
        return False
    return True


NOT_REPLACING = ("seeds", "rollout_workers")  # (more seeds extend a run; workers change no number)


def settings_replaced(out: Path, cfg: PaperConfig) -> list[str]:
    """The settings in which ``cfg`` differs from the finished run in ``out`` (its results.json), as ``name: was ->
    now``: a run of other settings replaces its results (and, for another recording, its demos). Empty for a new
    folder, an unfinished run, or a run of these settings (with other seeds: it is extended)."""
    try:
        was = json.loads((out / "results.json").read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return []
    if not isinstance(was, dict):
        return []
    now = json.loads(json.dumps(asdict(cfg), default=list))  # (tuples as results.json holds them: lists)
    show = {"n_validation": "validation", "data_seed": "seed", "ablation_ks": "ks",
            "ablation_success": "ablation training (--no-ablation-training)"}
    return [f"{show.get(k, k.replace('_', '-'))} {_shown(was.get(k))} -> {_shown(v)}" for k, v in now.items()
            if k not in NOT_REPLACING and k in was and not _same(k, was[k], v)]


def seeds_before(out: Path) -> int | None:
    """How many seeds the finished run in ``out`` holds (None: none there)."""
    try:
        seeds = json.loads((out / "results.json").read_text())["seeds"]
        return len(seeds) if isinstance(seeds, list) else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _same(key: str, was: object, now: object) -> bool:
    if key == "failure_mix" and isinstance(was, list) and isinstance(now, list):  # (modes of share 0 aside, as the
        try:                                                                     #  recording's check takes them)
            return _same_mix(format_failure_mix(tuple(map(tuple, was))), tuple(map(tuple, now)))
        except (TypeError, ValueError):
            return False
    return was == now


def _shown(v: object) -> str:
    if isinstance(v, list) and v and all(isinstance(x, list) and len(x) == 2 for x in v):  # (a failure mix)
        return format_failure_mix(tuple(map(tuple, v)))
    if isinstance(v, list):
        return ",".join("none" if x is None else str(x) for x in v)
    return "none" if v is None else str(v)
