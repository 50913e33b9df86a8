"""The evaluation metrics against hand-computed values."""
import math

import pytest

from qoq.eval.metrics import curation_accuracy, kendalls_w, mean_std


def test_kendalls_w():
    assert kendalls_w([["a", "b", "c"], ["a", "b", "c"], ["a", "b", "c"]]) == pytest.approx(1.0)
    assert kendalls_w([["a", "b", "c"], ["c", "b", "a"]]) == pytest.approx(0.0)
    # rank sums a=2, b=5, c=5 (mean 4): S = 4 + 1 + 1 = 6, W = 12 * 6 / (2^2 * (3^3 - 3)) = 0.75
    assert kendalls_w([["a", "b", "c"], ["a", "c", "b"]]) == pytest.approx(0.75)
    assert math.isnan(kendalls_w([["a", "b"]]))  # one ranking
    assert math.isnan(kendalls_w([["a"], ["a"]]))  # one item: was ZeroDivisionError
    with pytest.raises(ValueError, match="same items"):
        kendalls_w([["a", "b"], ["a", "c"]])


def test_kendalls_w_of_scores_takes_ties_as_ties():
    """Rankings were orders with ties broken by id, so a scorer that tied every trajectory got W = 1."""
    # r1: a=1, b=c=2.5 (T = 2^3 - 2 = 6); r2: 1, 2, 3. Rank sums 2, 4.5, 5.5 (mean 4): S = 6.5,
    # W = 12 * 6.5 / (2^2 * 24 - 2 * 6) = 78 / 84
    assert kendalls_w([{"a": 3, "b": 2, "c": 2}, {"a": 3, "b": 2, "c": 1}]) == pytest.approx(78 / 84)
    tied = dict.fromkeys("abcdefghij", 0.0)
    assert math.isnan(kendalls_w([tied, tied, tied]))
    assert kendalls_w([list("abcdefghij")] * 3) == pytest.approx(1.0)  # (what the id order gave)
    nan = float("nan")  # NaN scores rank last, tied with each other
    assert kendalls_w([{"a": 1, "b": nan, "c": nan}, {"a": 1, "b": 0, "c": -1}]) == pytest.approx(78 / 84)
    assert kendalls_w([{"a": 1, "b": 2, "c": 3}, ["c", "b", "a"]]) == pytest.approx(1.0)  # orders and scores mix


def test_curation_accuracy_and_mean_std():
    assert curation_accuracy({"g": 3, "b": 1}, {"g": True, "b": False}) == 0.75
    assert math.isnan(curation_accuracy({}, {}))
    m = mean_std([0.5, float("nan"), 1.0])
    assert (m["mean"], m["std"], m["n"]) == (0.75, 0.25, 2)


def test_a_diagnosis_read_back_with_null_metrics_renders():
    """NaN metrics are null in diagnosis.json; formatting one read back raised TypeError."""
    from qoq.eval.diagnose import format_diagnosis

    out = {"budget": 0, "modes": {"good": 1}, "retrained": {},
           "variants": {"v": {"kept_by_mode": {}, "mean_rank_by_mode": {"good": None}, "curation_accuracy": None}}}
    assert "| v | n/a | none | good n/a |" in format_diagnosis(out)


def test_a_seed_left_out_of_a_mean_is_counted_in_the_report():
    """mean_std drops NaN seeds (a seed whose selection was empty); the report showed the mean of the rest as if
    of every seed."""
    from qoq.eval.report import _pct

    assert _pct(mean_std([0.5, 0.7, 0.6])) == "60.0 ± 8.2"
    assert _pct(mean_std([0.5, float("nan"), 0.7])) == "60.0 ± 10.0 (2 of 3 seeds)"
    assert _pct(mean_std([float("nan"), 0.7])) == "70.0 (1 of 2 seeds)"
    assert _pct(mean_std([float("nan")])) == "— (0 of 1 seeds)"
    assert _pct(mean_std([0.25])) == "25.0"


def test_the_score_plot_cuts_at_the_run_budget_and_the_k_line_says_what_k_did(tmp_path, monkeypatch):
    """score_distribution.png drew its top-N cut at the default budget (the number of successes), not the
    run's --budget; results.md said "OPORP k = 8192" also where k was no fewer bins than the parameters."""
    import numpy as np

    from qoq.eval import report
    from qoq.indexer.engine import Engine
    from qoq.indexer.trajectory import Trajectory

    seen, real = [], Engine.ranking
    monkeypatch.setattr(Engine, "ranking", staticmethod(lambda t, s, budget=None: seen.append(budget) or real(t, s, budget)))
    train = [Trajectory(f"t{i}", np.zeros((3, 2)), np.zeros((3, 1)), i % 2 == 0) for i in range(4)]
    report.score_plots(tmp_path, train, np.arange(12, dtype=float), budget=1)
    assert seen == [1]
    k = {"config": {"proj_dim": 8192}}
    assert report._k_text({**k, "n_gradient_params": 6830}).startswith("OPORP k = 8192 (no fewer bins than the 6,830")
    assert report._k_text({**k, "n_gradient_params": 10000}) == "OPORP k = 8192 (10,000 gradient parameters)"
    assert report._k_text({"config": {"proj_dim": None}, "n_gradient_params": 50}) == "exact gradients (50 parameters)"


def test_a_validation_initialisation_that_never_succeeds_is_left_out_not_kept(monkeypatch):
    """Its last (failed) try was kept as a positive validation demo, with only a log line."""
    import numpy as np

    from qoq.eval import paired
    from qoq.indexer.trajectory import Trajectory

    never = paired.validation_init_seeds(1)[0]  # the first validation initialisation fails every try

    def fake(env, init_seed, mode, noise_seed, noise_std=0.0):
        ok = (mode == "good") != (init_seed == never)
        return Trajectory("x", np.zeros((3, 2)), np.zeros((3, 1)), ok, {"mode": mode, "can_location": "bin"})

    monkeypatch.setattr(paired, "record_demo", fake)
    train, val, stats = paired.make_paired(2, n_validation=2, progress=False, env=object(), return_stats=True,
                                           failure_mix=(("toss", 1.0),))
    assert [t.trajectory_id for t in val] == ["val_0", "val_1"] and all(t.success for t in val)
    assert stats["attempts"]["validation_left_out"] == 1 and "good_kept_mislabelled" not in stats["attempts"]
    assert len(train) == 4


def test_eval_commands_do_not_print_robosuites_import_warnings(tmp_path):
    """The sim check imported robosuite bare, before the filter of its optional-extra warnings: five
    '[robosuite WARNING]' lines on every eval command, also one refused at once."""
    import subprocess
    import sys

    import pytest

    pytest.importorskip("robosuite")
    (tmp_path / "f").write_text("x")
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "eval", "make-paired", "--out", str(tmp_path / "f"),
                        "--pairs", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "refusing to replace it" in r.stderr
    assert "robosuite WARNING" not in r.stderr + r.stdout


def test_wilson_and_fisher_against_a_brute_force_reference_and_published_values():
    """Success rates get intervals and tests (results.md had a mean +- population std over 3 seeds only)."""
    import itertools
    import math

    from qoq.eval.metrics import fisher_exact, pooled_success, wilson_interval

    def fisher_reference(k1, n1, k2, n2):  # every table with these margins, by enumeration of outcomes' counts
        probs = {}
        for x in range(0, n1 + 1):
            y = k1 + k2 - x
            if 0 <= y <= n2:
                probs[x] = math.comb(n1, x) * math.comb(n2, y) / math.comb(n1 + n2, k1 + k2)
        return sum(p for p in probs.values() if p <= probs[k1] * (1 + 1e-9))

    for k1, n1, k2, n2 in itertools.product((0, 3, 9, 10), (10,), (0, 5, 12), (12,)):
        assert abs(fisher_exact(k1, n1, k2, n2) - fisher_reference(k1, n1, k2, n2)) < 1e-12
    # scipy.stats.fisher_exact / binomtest(...).proportion_ci(method="wilson"), run once by hand
    assert abs(fisher_exact(141, 150, 118, 150) - 0.00015827154050862124) < 1e-12
    assert abs(fisher_exact(141, 150, 145, 150) - 0.4126507145911408) < 1e-10
    assert abs(fisher_exact(148, 150, 83, 150) / 9.039179492629716e-22 - 1) < 1e-8
    np_ = [wilson_interval(141, 150), wilson_interval(0, 5), wilson_interval(5, 5)]
    want = [(0.8899102291652979, 0.9681159557907947), (0.0, 0.43448246478317476), (0.5655175352168251, 1.0)]
    for got, w in zip(np_, want):
        assert abs(got[0] - w[0]) < 1e-12 and abs(got[1] - w[1]) < 1e-12
    per_seed = [{"episodes": {"qoq": [True, True, False], "random": [False, False, True]}},
                {"episodes": {"qoq": [True, True], "random": [True, False]}}]
    pooled = pooled_success(per_seed, ["qoq", "random"])
    assert (pooled["qoq"]["successes"], pooled["qoq"]["episodes"], pooled["random"]["successes"]) == (4, 5, 2)
    assert pooled["qoq"]["fisher_p_vs_qoq"] is None
    assert abs(pooled["random"]["fisher_p_vs_qoq"] - fisher_reference(2, 5, 4, 5)) < 1e-12
    assert pooled_success([{"success_rate": {}}], ["qoq"]) == {}  # (committed runs from before episodes were kept)


def test_mcnemar_and_the_interval_over_seeds_against_published_values():
    """results.md gave Wilson intervals and Fisher's test over pooled rollouts alone: they take the 150 rollouts
    of 3 trainings as independent, and ignore that every method is rolled out from the same initialisations
    (a review: mean influence's 42 / 30 / 20 of 50 read 53-69 %). Values from scipy (binomtest, t.ppf), run
    once by hand."""
    import random

    from qoq.eval.metrics import mcnemar_exact, pooled_success, seed_interval

    assert mcnemar_exact([False] * 8 + [True] * 142, [True] * 150) == 0.0078125  # binomtest(0, 8).pvalue
    assert mcnemar_exact([True] * 3 + [False] * 7, [False] * 3 + [True] * 7) == 0.34375  # binomtest(3, 10)
    assert mcnemar_exact([True, False], [True, False]) == 1.0
    with pytest.raises(ValueError, match="unequal length"):
        mcnemar_exact([True], [True, False])
    rng = random.Random(0)  # against a brute-force sign test over the discordant pairs
    for _ in range(20):
        a, b = [rng.random() < 0.6 for _ in range(30)], [rng.random() < 0.7 for _ in range(30)]
        n01, n10 = sum(x and not y for x, y in zip(a, b)), sum(y and not x for x, y in zip(a, b))
        n = n01 + n10
        pk = [math.comb(n, k) / 2 ** n for k in range(n + 1)]
        want = min(1.0, sum(p for p in pk if p <= pk[n01] * (1 + 1e-12))) if n else 1.0
        assert abs(mcnemar_exact(a, b) - want) < 1e-12
    lo, hi = seed_interval([42 / 50, 30 / 50, 20 / 50])  # scipy: mean -+ t.ppf(.975, 2) * sd / sqrt(3)
    assert abs(lo - 0.06607078546778089) < 1e-6 and hi == 1.0
    assert seed_interval([0.5]) != seed_interval([0.5])  # (nan: one seed)
    per_seed = [{"episodes": {"qoq": [True, True, False], "random": [False, True, True]}},
                {"episodes": {"qoq": [True, True], "random": [False, False]}}]
    pooled = pooled_success(per_seed, ["qoq", "random"])
    assert pooled["qoq"]["mcnemar_p_vs_qoq"] is None
    assert pooled["random"]["mcnemar_p_vs_qoq"] == mcnemar_exact([False, True, True, False, False],
                                                                 [True, True, False, True, True])
    assert pooled["random"]["seeds_t95"] == list(seed_interval([2 / 3, 0.0]))


def test_failed_demos_kept_are_counted_by_mode_and_seed():
    from qoq.eval.metrics import failed_kept_by_mode

    meta = {"a": {"mode": "good"}, "b": {"mode": "toss"}, "c": {"mode": "wrong_bin"}, "d": {"mode": "wrong_bin"}}
    per_seed = [{"kept_pairs": {"qoq": {"a": 5, "c": 4, "d": 3}, "br": {"b": 1, "c": 0}}},
                {"kept_pairs": {"qoq": {"a": 5, "b": 2}, "br": {"a": 2}}}]
    assert failed_kept_by_mode(per_seed, meta) == {"qoq": {"toss": [0, 1], "wrong_bin": [2, 0]},
                                                   "br": {"toss": [1, 0], "wrong_bin": [0, 0]}}
    assert failed_kept_by_mode([{"seed": 0}], meta) == {} and failed_kept_by_mode(per_seed, {}) == {}
    # by the simulator's label, not the scripted mode: a good demo that failed counts (under "good"), a
    # wrong-bin demo that succeeded does not (it counted, and the failed good one was never shown: a review)
    labels = {"a": False, "b": False, "c": True, "d": False}
    assert failed_kept_by_mode(per_seed, meta, labels) == {"qoq": {"good": [1, 1], "toss": [0, 1], "wrong_bin": [1, 0]},
                                                           "br": {"good": [0, 1], "toss": [1, 0], "wrong_bin": [0, 0]}}


def test_make_paired_keeps_each_demos_meta_as_eval_paper_does(tmp_path, monkeypatch, capsys):
    """qoq eval make-paired wrote the stores without their trajectory_meta (which good demo pairs with which
    bad one, the failure mode, init seed, grasp and release steps): with the ids shuffled, the pairing was
    lost (found by a review of the eval harness). Recorded by a stand-in for the scripted expert."""
    import json

    import numpy as np
    import pytest
    import zarr

    pytest.importorskip("robosuite")
    from qoq.cli.main import main
    from qoq.eval import paired
    from qoq.indexer.trajectory import Trajectory

    def fake(env, init_seed, mode, noise_seed, noise_std=0.0):
        act = np.zeros((5, 7), np.float32)
        act[2:, 6] = 1.0
        return Trajectory("x", np.zeros((5, 23), np.float32), act, mode == "good",
                          {"mode": mode, "can_location": "bin", "init_seed": init_seed, "grasp_step": 2,
                           "release_step": 4})

    monkeypatch.setattr(paired, "record_demo", fake)
    monkeypatch.setattr(paired, "make_env", lambda *a, **k: object())
    out = tmp_path / "can.zarr"
    assert main(["eval", "make-paired", "--pairs", "2", "--validation", "1", "--out", str(out)]) == 0
    meta = zarr.open_group(str(out), mode="r").attrs["trajectory_meta"]
    assert len(meta) == 4 and sorted(m["pair"] for m in meta.values()) == [0, 0, 1, 1]
    assert {m["mode"] == "good" for m in meta.values()} == {True, False} and all("init_seed" in m for m in meta.values())
    stats = json.loads((tmp_path / "can_stats.json").read_text())
    assert stats["trajectory_meta"]["train"] == meta
    cut = zarr.open_group(str(tmp_path / "can_validation_grasp_move.zarr"), mode="r").attrs["trajectory_meta"]
    assert [m["cropped_from_step"] for m in cut.values()] == [2]
    said = capsys.readouterr()
    assert "bad demos by failure mode:" in said.out and "can_stats.json" in said.out and "note:" not in said.err
    assert main(["eval", "make-paired", "--pairs", "2", "--validation", "1", "--out", str(out)]) == 0
    assert "holds a recording (4 trajectories, with success labels): this run will replace it" in capsys.readouterr().err


def test_the_failed_kept_table_reads_per_seed():
    """Cells "2 / 1" under "toss (of 2)" read as "2 of 1" (a user walkthrough): the header says per seed, the
    seeds' counts are a list."""
    from qoq.eval.report import _failed_kept_table

    rows = _failed_kept_table({"failed_kept_by_mode": {"qoq": {"toss": [2, 1]}},
                               "data": {"modes": {"toss": {"count": 2}}}})
    assert "| Method | toss (of 2), per seed |" in rows and "| QoQ | 2, 1 |" in rows


def test_the_score_curves_take_the_failure_modes_in_turn(tmp_path):
    """The curves were the first 4 failed demos in store order, often of one mode, unnamed (the eval
    walkthrough): the modes recorded in data/stats.json are taken in turn and named in the legend."""
    import json

    import numpy as np

    from qoq.eval.report import _curves, _recorded_modes, score_plots
    from qoq.indexer.trajectory import Trajectory

    modes = {"g0": "good", "d0": "drop", "d1": "drop", "d2": "drop", "t0": "toss", "w0": "wrong_bin", "g1": "good"}
    train = [Trajectory(t, np.zeros((4, 3), np.float32), np.zeros((4, 2), np.float32), m == "good") for t, m in modes.items()]
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "stats.json").write_text(json.dumps({"trajectory_meta": {"train": {
        t: {"mode": m, "pair": 0} for t, m in modes.items()}}}))
    got = _recorded_modes(tmp_path)
    assert got == modes and _recorded_modes(tmp_path / "nowhere") == {}
    assert _curves(train, False, 4, got) == [("d0", "drop"), ("t0", "toss"), ("w0", "wrong_bin"), ("d1", "drop")]
    assert _curves(train, True, 4, got) == [("g0", None), ("g1", None)]
    assert _curves(train, False, 2, {}) == [("d0", None), ("d1", None)]  # (no stats: store order, unnamed)
    (tmp_path / "plots").mkdir()
    scores = np.linspace(0, 1, sum(len(t) for t in train), dtype=np.float32)
    assert score_plots(tmp_path / "plots", train, scores, budget=2, modes=got) == ["score_distribution.png",
                                                                                   "score_curves.png"]
    assert (tmp_path / "plots" / "score_curves.png").stat().st_size > 1000
