"""End-to-end harness runs at their smallest size (real MuJoCo, real gRPC server)."""
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("robosuite")

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def test_training_lowers_the_loss():
    from conftest import synthetic_trajectories
    from qoq.indexer.policies import build
    from qoq.indexer.train import TrainConfig, train_policy

    for name in ("transformer", "mlp", "flow"):
        p = build(name, obs_dim=5, action_dim=2, **({"d_model": 32, "ff": 64} if name == "transformer" else {}))
        res = train_policy(p, synthetic_trajectories(6), TrainConfig(steps=150, batch_size=64), progress=False)
        assert res.last < res.first - 0.1, (name, res.first, res.last)


def test_tiny_eval_paper_writes_every_output(tmp_path):
    out = tmp_path / "results"
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "eval", "paper", "--task", "can", "--seeds", "1",
                        "--out", str(out), "--pairs", "3", "--validation", "2", "--rollouts", "2",
                        "--rollout-horizon", "30", "--train-steps", "20", "--br-steps", "20", "--ks", "256,none",
                        "--width", "32", "--failure-mix", "drop=0.5,wrong_bin=0.5"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["failure_mix"] == [["drop", 0.5], ["wrong_bin", 0.5]]
    stats = json.loads((out / "data" / "stats.json").read_text())
    assert {m["mode"] for m in stats["trajectory_meta"]["train"].values()} == {"good", "drop", "wrong_bin"}
    for m in ("qoq", "mean_influence", "behavior_retrieval", "random", "all_data", "oracle"):
        for key in ("curation_accuracy", "success_rate"):
            assert set(res["methods"][m][key]) >= {"mean", "std"}
            assert 0.0 <= res["methods"][m][key]["mean"] <= 1.0
    assert set(res["kendall_w"]) == {"qoq", "mean_influence", "behavior_retrieval"}
    assert res["n_train_trajectories"] == 6 and res["n_successful_train_trajectories"] == 3
    from qoq.indexer.storage import read_zarr

    train = read_zarr(out / "data" / "train.zarr")
    good = sum(len(t) for t in train if t.success) / sum(len(t) for t in train)
    assert res["methods"]["all_data"]["curation_accuracy"]["mean"] == pytest.approx(good)
    assert res["methods"]["oracle"]["curation_accuracy"]["mean"] == 1.0  # the successful demos, trained and rolled out
    assert (out / "checkpoints" / "oracle_seed0.pt").is_file()
    assert "| Oracle (simulator labels) |" in (out / "results.md").read_text()
    kept = res["failed_kept_by_mode"]  # what slipped through, per method, mode and seed
    assert set(kept) == set(res["methods"]) - {"all_data"} and set(kept["qoq"]) == {"drop", "wrong_bin"}
    assert all(v == [0] for v in kept["oracle"].values())
    meta = stats["trajectory_meta"]["train"]
    qoq_kept = res["per_seed"][0]["kept_pairs"]["qoq"]
    assert sum(kept["qoq"][m][0] for m in kept["qoq"]) == sum(meta[t]["mode"] != "good" for t in qoq_kept)
    assert sum(qoq_kept.values()) and sum(n for t, n in qoq_kept.items() if meta[t]["mode"] == "good") / sum(
        qoq_kept.values()) == pytest.approx(res["methods"]["qoq"]["curation_accuracy"]["mean"])
    assert "## Failed demos kept, by failure mode" in (out / "results.md").read_text()
    ab = res["ablations"]
    assert {"pairwise", "budget_sweep", "layers", "proj_dim", "rollout_validation"} <= set(ab)
    assert set(ab["proj_dim"]) == {"256", "exact"}
    layers = ab["layers"]  # the paper's own layer choice (the blocks alone) is one of the variants
    assert layers["blocks (the paper's)"]["n_params"] == layers["blocks.0"]["n_params"] + layers["blocks.1"]["n_params"]
    assert layers["default (blocks+head)"]["n_params"] > layers["blocks (the paper's)"]["n_params"]
    md = (out / "results.md").read_text()
    assert "| QoQ |" in md and "99.4" in md  # the paper's number beside ours
    n = {m: stats["modes"][m]["count"] for m in ("drop", "wrong_bin")}  # what was recorded, beside what was asked
    assert sum(n.values()) == 3 and (f"failure modes: drop 50 %, wrong_bin 50 % asked; recorded bad demos: "
                                     f"drop {n['drop']}, wrong_bin {n['wrong_bin']})") in md
    assert "| rollouts as validation" in md  # its row, or why it was not run (it was left out without a word)
    assert "multi-object real-robot" in md  # the paper's Kendall's W is of another experiment
    assert "no co-training on the validation demos" in md  # (what "Behavior Retrieval" is here)
    assert "share of the kept state-action pairs" in md and "not the paper's images" in md
    assert "Too small to compare success rates" in md  # (20 training steps: the oracle's policy fails)
    assert res["provenance"]["command"] and res["provenance"]["versions"]["torch"]
    for png in ("success_and_accuracy.png", "accuracy_vs_budget.png", "score_distribution.png", "score_curves.png"):
        assert (out / "plots" / png).stat().st_size > 1000
    # the pair-wise ablation also against the whole validation demos (the cut ones hold no reaching)
    assert 0.0 <= ab["pairwise_full_validation"]["curation_accuracy"] <= 1.0
    assert 0.0 <= ab["pairwise_full_validation"]["success_rate"] <= 1.0  # (trained and rolled out, as pair-wise)
    row = next(x for x in md.splitlines() if x.startswith("| pair-wise selection (whole validation demos"))
    assert row.rstrip(" |").split("|")[-1].strip() == f"{100 * ab['pairwise_full_validation']['success_rate']:.1f}"
    assert "Curation accuracy (%) by budget N" in md and "population std" in md
    row = next(x for x in md.splitlines() if x.startswith("| QoQ |")).split("|")
    assert "±" not in row[2] and "±" not in row[4]  # one seed: no spread shown (it read '± 0.0')
    ep = res["per_seed"][0]["episodes"]  # per episode, the same initialisations for every method
    assert len(ep["init_seeds"]) == 2 and all(len(ep[m]) == 2 for m in res["methods"])
    # results.md links the plots of this run alone (an --out reused kept an older run's, and linked them)
    (out / "plots" / "old_run.png").write_bytes(b"x")
    from qoq.eval.report import write_report

    write_report(out, res, train, {})
    assert "old_run.png" not in (out / "results.md").read_text()
    for split in ("train", "validation", "validation_grasp_move"):
        assert (out / "data" / f"{split}.zarr").is_dir()


def test_tiny_eval_paper_with_the_flow_policy(tmp_path):
    """--policy flow runs every stage, its layer ablation over the flow policy's own modules (it used to
    ask for the transformer's and stop there)."""
    from qoq.cli.main import main

    out = tmp_path / "flow"
    assert main(["eval", "paper", "--seeds", "1", "--out", str(out), "--pairs", "3", "--validation", "2",
                 "--rollouts", "1", "--rollout-horizon", "10", "--train-steps", "10", "--br-steps", "10",
                 "--ks", "256", "--width", "32", "--policy", "flow", "--no-ablation-training",
                 "--rollout-workers", "1"]) == 0
    res = json.loads((out / "results.json").read_text())
    layers = res["ablations"]["layers"]
    assert set(layers) == {"observation encoder", "action head", "default", "all"}
    assert layers["all"]["n_params"] == layers["observation encoder"]["n_params"] + layers["action head"]["n_params"]
    assert "| QoQ |" in (out / "results.md").read_text()


def test_tiny_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "demo", "--out", str(out), "--pairs", "2", "--validation", "1",
                        "--train-steps", "20", "--stations", "2", "--hz", "0", "--width", "32", "--proj-dim", "512"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "Curation accuracy" in r.stdout and "server stopped (exit code 0)" in r.stdout
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert len(summary["ranking"]) == 4 and len(summary["kept"]) == 2
    assert summary["offline_vs_streamed_max_abs_diff"] < 1e-4
    for f in ("report.md", "score_distribution.png", "score_curves.png", "ranking.png"):
        assert (out / "report" / f).stat().st_size > 500
    assert (out / "policy.pt").exists() and (out / "index" / "index.json").exists()
    assert (out / "store").is_dir()
    finished = [line for line in r.stdout.splitlines() if "demonstrations finished (" in line]
    assert [line.split("/")[0] for line in finished] == ["1", "2", "3", "4"], r.stdout  # one line per demo, in a log
    from qoq.eval.demo import check_out

    check_out(out)  # a second run may write into it again
    (out / "qoq_demo.json").unlink()
    check_out(out)  # as may one into a folder a demo wrote before it marked its folders (index, store: QoQ's)
    # no server left behind
    ps = subprocess.run(["pgrep", "-f", "--", f"--store {out / 'store'}"], capture_output=True, text=True)
    assert ps.stdout.strip() == ""


def test_a_terminated_demo_stops_its_server(tmp_path):
    """SIGTERM (timeout, a CI cancel) left the demo's server and its featurizer child running for ever:
    the server runs in its own session, and only Ctrl-C ran the demo's clean-up."""
    import signal
    import time

    out = tmp_path / "demo"
    p = subprocess.Popen([sys.executable, "-m", "qoq.cli", "demo", "--out", str(out), "--pairs", "2", "--validation",
                          "1", "--train-steps", "20", "--stations", "1", "--hz", "2", "--width", "32", "--proj-dim",
                          "512"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in p.stdout:
            if "stream" in line.lower() and "station" in line.lower():  # the streaming stage has begun
                break
        time.sleep(1.0)
        assert subprocess.run(["pgrep", "-f", "--", f"--store {out / 'store'}"], capture_output=True).stdout.strip()
        p.send_signal(signal.SIGTERM)
        assert p.wait(60) == 143  # (128 + SIGTERM, after its clean-up)
    finally:
        p.kill()
    deadline = time.time() + 15
    while time.time() < deadline and subprocess.run(["pgrep", "-f", "--", str(out / "index")], capture_output=True).stdout.strip():
        time.sleep(0.2)
    assert not subprocess.run(["pgrep", "-f", "--", str(out / "index")], capture_output=True).stdout.strip()


def test_a_demo_server_interrupted_while_it_starts_is_stopped(tmp_path):
    """An interrupt while start_server waits for 'listening on' (the engine and featurizer child
    loading) left the server running: it was never returned to the code that stops it."""
    import signal
    import time

    from server_fixtures import build_artefacts

    art = build_artefacts(tmp_path / "art")
    store = tmp_path / "store"
    code = ("import sys; from pathlib import Path; from qoq.cli.interrupts import terminate_as_interrupt; "
            "from qoq.eval.demo import start_server; print('ready', flush=True)\n"
            "with terminate_as_interrupt():\n"
            f"    start_server(Path({str(art.index)!r}), Path({str(store)!r}), Path({str(tmp_path / 'log')!r}))")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        deadline = time.time() + 30
        while time.time() < deadline and not subprocess.run(["pgrep", "-f", "--", f"--store {store}"],
                                                            capture_output=True).stdout.strip():
            time.sleep(0.05)
        p.send_signal(signal.SIGTERM)  # while the server starts
        p.wait(30)
    finally:
        p.kill()
    time.sleep(1.0)
    assert not subprocess.run(["pgrep", "-f", "--", f"--store {store}"], capture_output=True).stdout.strip()
    assert not subprocess.run(["pgrep", "-f", "--", str(art.index)], capture_output=True).stdout.strip()


def test_an_interrupt_while_popen_waits_for_the_exec_stops_the_server(tmp_path, monkeypatch):
    """A signal whose handler ran inside Popen (it waits for the child's exec) lost the process: Popen
    re-raised without returning it, and the server ran on. The signal now waits for Popen, then stops it."""
    import signal

    from qoq.cli.interrupts import terminate_as_interrupt
    from qoq.eval import demo

    real, made = subprocess.Popen, []

    def popen_taking_a_signal(cmd, **kw):  # a stand-in server; the SIGTERM comes while "Popen" runs
        p = real([sys.executable, "-c", "import time; time.sleep(60)"], **kw)
        made.append(p)
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)  # (the handler runs here, inside Popen)
        return p

    monkeypatch.setattr(demo.subprocess, "Popen", popen_taking_a_signal)
    started: list = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with terminate_as_interrupt():
                demo.start_server(tmp_path / "i", tmp_path / "s", tmp_path / "log", started=started)
        assert made and made[0].poll() is not None and started == made  # stopped, and handed to the caller

        def popen_failing_after_a_signal(cmd, **kw):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.2)
            raise OSError("no such interpreter")

        monkeypatch.setattr(demo.subprocess, "Popen", popen_failing_after_a_signal)
        with pytest.raises(KeyboardInterrupt) as e:  # the interrupt is not lost to the failure it came with
            with terminate_as_interrupt():
                demo.start_server(tmp_path / "i", tmp_path / "s", tmp_path / "log")
        assert isinstance(e.value.__context__, OSError)
    finally:
        for p in made:
            if p.poll() is None:
                p.kill()
                p.wait(5)


def test_demo_without_sim_extra_says_so(monkeypatch, capsys):
    import builtins

    from qoq.cli.main import main

    real = builtins.__import__

    def fake(name, *a, **kw):
        if name in ("robosuite", "mujoco"):
            raise ImportError(f"No module named {name!r}")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", fake)
    assert main(["demo", "--out", "/tmp/never"]) == 3
    assert "needs the 'sim' extra" in capsys.readouterr().err


def test_rollout_pool_matches_sequential_rollouts(tmp_path):
    import torch

    from qoq.eval.env import make_env
    from qoq.eval.rollout import RolloutPool, rollout
    from qoq.indexer.policies import build, load_checkpoint, save_checkpoint

    torch.manual_seed(0)
    ckpt = save_checkpoint(build("mlp", obs_dim=23, action_dim=7, hidden=16), tmp_path / "p.pt")
    seeds = [11, 12, 13]
    seq = rollout(load_checkpoint(ckpt), make_env("can"), seeds, progress=False, record=True, horizon=15)
    pool = RolloutPool(workers=2)
    try:
        par = pool.run(str(ckpt), seeds, horizon=15, record=True, progress=False)
    finally:
        pool.close()
    assert par.init_seeds == seeds and par.success == seq.success and par.steps == seq.steps
    for a, b in zip(seq.trajectories, par.trajectories):
        np.testing.assert_allclose(a.obs, b.obs, atol=1e-5)


def test_diagnose_on_a_tiny_paper_run(tmp_path, capsys):
    from qoq.cli.main import main

    out = tmp_path / "r"
    assert main(["eval", "paper", "--seeds", "1", "--out", str(out), "--pairs", "3", "--validation", "2",
                 "--rollouts", "1", "--rollout-horizon", "10", "--train-steps", "10", "--br-steps", "10",
                 "--ks", "256", "--width", "32", "--no-ablation-training", "--rollout-workers", "1",
                 "--proj-dim", "512", "--budget", "2"]) == 0
    assert json.loads((out / "results.json").read_text())["budget"] == 2  # --budget, not the default 3
    assert main(["eval", "diagnose", "--results", str(out)]) == 0
    d = json.loads((out / "diagnosis.json").read_text())
    from qoq.indexer.policies import checkpoint_extra
    run_id = json.loads((out / "results.json").read_text())["training_id"]
    assert d["training_id"] == run_id == checkpoint_extra(out / "checkpoints" / "all_data_seed0.pt")["training_id"]
    assert "default (grasp-and-move validation, blocks+head, k=512, max)" in d["variants"]  # the run's k
    assert sum(d["modes"].values()) == 6 and d["modes"]["good"] == 3
    for v in d["variants"].values():
        assert "skipped" not in v
        assert sum(v["kept_by_mode"].values()) == d["budget"] == 2  # the run's --budget (diagnose used the default, 3)
    assert (out / "diagnosis.md").read_text().startswith("# Curation by failure mode")
    assert set(d["phases"]) == set(d["modes"]) and (out / "plots" / "score_by_phase.png").stat().st_size > 0
    assert "Pair scores by phase" in (out / "diagnosis.md").read_text()
    # a re-trained policy variant, rolled out; a second call keeps it and adds another
    assert main(["eval", "diagnose", "--results", str(out), "--retrain", "mlp", "--rollouts", "1"]) == 0
    assert main(["eval", "diagnose", "--results", str(out), "--retrain", "transformer_x4", "flow"]) == 0
    assert main(["eval", "diagnose", "--results", str(out), "--retrain", "mlp", "--retrain-seeds", "1",
                 "--rollouts", "1"]) == 0
    d = json.loads((out / "diagnosis.json").read_text())
    assert set(d["retrained"]) == {"mlp/seed0", "mlp/seed1", "transformer_x4/seed0", "flow/seed0"}
    assert d["retrained"]["flow/seed0"]["policy"] == "flow"
    mlp, x4 = d["retrained"]["mlp/seed0"], d["retrained"]["transformer_x4/seed0"]
    assert d["retrained"]["mlp/seed1"]["seed"] == 1 and d["retrained"]["mlp/seed1"]["success_rate"]["seed"] == 1
    assert "Across seeds" in (out / "diagnosis.md").read_text()
    assert mlp["policy"] == "mlp" and mlp["train_steps"] == 10 and x4["train_steps"] == 40
    assert sum(mlp["kept_by_mode"].values()) == 2 and 0 <= mlp["curation_accuracy"] <= 1
    assert set(mlp["success_rate"]) >= {"all_data", "qoq", "behavior_retrieval"} and "success_rate" not in x4
    assert (out / "diagnose" / "mlp" / "checkpoints" / "qoq_seed0.pt").exists()
    assert "Re-trained all-data policy" in (out / "diagnosis.md").read_text()
    assert main(["eval", "diagnose", "--results", str(out), "--retrain", "nope"]) == 2
    kept = (out / "diagnosis.json").read_text()
    assert main(["eval", "diagnose", "--results", str(out), "--seed", "5"]) == 2  # no such seed: nothing rewritten
    assert (out / "diagnosis.json").read_text() == kept
    # re-trained variants of another recording (the folder was re-recorded since) are dropped, not shown
    (out / "diagnosis.json").write_text(json.dumps({**json.loads(kept), "data": {**d["data"], "n_pairs": 99}}))
    assert main(["eval", "diagnose", "--results", str(out)]) == 0
    assert json.loads((out / "diagnosis.json").read_text())["retrained"] == {}
    from qoq.eval.diagnose import kept_retrained  # nor those of another budget (a rerun with another --budget)

    kept_d = json.loads(kept)
    assert kept_retrained(kept_d, kept_d["data"], kept_d.get("training_id"), kept_d["budget"]) == kept_d["retrained"]
    assert kept_retrained(kept_d, kept_d["data"], kept_d.get("training_id"), kept_d["budget"] + 1) == {}
    # a checkpoint left by an earlier run with more seeds and other settings is refused, not diagnosed
    import torch

    from qoq.indexer.policies import build, save_checkpoint
    torch.manual_seed(0)
    save_checkpoint(build("transformer", obs_dim=23, action_dim=7, history=4, d_model=32, ff=128),
                    out / "checkpoints" / "all_data_seed2.pt", {"tag": "all_data", "seed": 2, "training_id": "old"})
    kept = (out / "diagnosis.json").read_text()
    assert main(["eval", "diagnose", "--results", str(out), "--seed", "2"]) == 2
    assert "leftover of an earlier `qoq eval paper` run" in capsys.readouterr().err
    assert (out / "diagnosis.json").read_text() == kept
    # (found by a review) data/ re-recorded by a rerun stopped before its results: diagnosed with the old
    # results.json and checkpoints; a missing or damaged results.json; flags ignored without --retrain
    stats = (out / "data" / "stats.json").read_text()
    (out / "data" / "stats.json").write_text(json.dumps({**json.loads(stats), "failure_mix": "drop=1"}))
    assert main(["eval", "diagnose", "--results", str(out)]) == 2
    err = capsys.readouterr().err
    assert "data was recorded for other settings (" in err and "than results.json's run (" in err
    (out / "data" / "stats.json").write_text(stats)
    results = (out / "results.json").read_text()
    for junk in ("[1, 2]", '{"config": '):
        (out / "results.json").write_text(junk)
        assert main(["eval", "diagnose", "--results", str(out)]) == 2
        assert "error:" in capsys.readouterr().err
    (out / "results.json").unlink()
    assert main(["eval", "diagnose", "--results", str(out)]) == 2
    assert "not a finished `qoq eval paper` run" in capsys.readouterr().err
    (out / "results.json").write_text(results)
    assert main(["eval", "diagnose", "--results", str(out), "--rollouts", "2"]) == 2
    assert "name them with --retrain" in capsys.readouterr().err
    assert (out / "diagnosis.json").read_text() == kept
    # (found by a review) a rerun that trains other checkpoints (the same demos) left the diagnosis of the old
    # ones beside its results, their training_id unshown; results.md names k beside the gradient parameters
    assert f"training_id {run_id}" in (out / "diagnosis.md").read_text()
    assert main(["eval", "paper", "--seeds", "1", "--out", str(out), "--pairs", "3", "--validation", "2",
                 "--rollouts", "1", "--rollout-horizon", "10", "--train-steps", "11", "--br-steps", "10",
                 "--ks", "256", "--width", "32", "--no-ablation-training", "--rollout-workers", "1",
                 "--proj-dim", "512", "--budget", "2", "--replace"]) == 0  # (other settings: refused without it)
    assert not [n for n in ("diagnosis.md", "diagnosis.json", "plots/score_by_phase.png") if (out / n).exists()]
    n_params = json.loads((out / "results.json").read_text())["n_gradient_params"]
    assert f"OPORP k = 512 ({n_params:,} gradient parameters)" in (out / "results.md").read_text()


def test_diagnose_keeps_retrained_variants_only_of_this_recording_and_these_settings(capsys):
    from qoq.eval.diagnose import kept_retrained

    data, run = {"n_pairs": 3, "seed": 0}, "0c84bb183caa31e3"
    before = {"data": data, "training_id": run, "retrained": {"mlp/seed0": {"policy": "mlp"}}}
    assert kept_retrained(before, data, run) == before["retrained"]
    assert kept_retrained({"retrained": before["retrained"]}, data, run) == before["retrained"]  # older: cannot tell
    assert kept_retrained(before, {**data, "n_pairs": 99}, run) == {}
    assert "another recording" in capsys.readouterr().err
    assert kept_retrained(before, data, "fedcba9876543210") == {}  # e.g. eval paper rerun with other --train-steps
    assert "another `qoq eval paper` run's settings" in capsys.readouterr().err
    # a diagnosis of a run from before training ids were recorded says nothing of them (a null written there
    # would have counted as "cannot tell" for ever after)
    assert kept_retrained({**before, "training_id": None}, data, run) == {}


def test_scores_by_phase_of_the_demo(tmp_path):
    """by_phase against a hand count: phases cut at the grasp and release steps, a demo without a
    release has no after-release part, and each mode's phase means weighted by pairs give its pair mean."""
    from qoq.eval.phases import by_phase, phase_plot, phase_table
    from qoq.indexer.trajectory import Trajectory

    def traj(tid, n):
        return Trajectory(tid, np.zeros((n, 2), np.float32), np.zeros((n, 1), np.float32))

    train = [traj("g", 6), traj("b", 5), traj("b2", 4)]
    scores = np.array([1, 1, 2, 2, 2, 4,   0, 0, 3, 3, 3,   5, 5, 7, 7], float)
    meta = {"g": {"mode": "good", "grasp_step": 2, "release_step": 5},
            "b": {"mode": "toss", "grasp_step": 2, "release_step": None},
            "b2": {"mode": "toss", "grasp_step": 1, "release_step": 3}}
    ph = by_phase(train, scores, meta)
    assert ph["good"]["reach"] == {"mean_score": 1.0, "pairs": 2, "share": 2 / 6}
    assert ph["good"]["carry"]["mean_score"] == 2.0 and ph["good"]["after release"]["mean_score"] == 4.0
    assert ph["toss"]["reach"]["pairs"] == 3 and ph["toss"]["reach"]["mean_score"] == 5 / 3  # 0, 0, 5
    assert ph["toss"]["carry"]["pairs"] == 5 and ph["toss"]["carry"]["mean_score"] == (9 + 12) / 5
    assert ph["toss"]["after release"] == {"mean_score": 7.0, "pairs": 1, "share": 1 / 9}  # b never released
    per = dict(zip([t.trajectory_id for t in train], np.split(scores, np.cumsum([len(t) for t in train])[:-1])))
    for mode, ids in (("good", ["g"]), ("toss", ["b", "b2"])):
        phases = [ph[mode][p] for p in ("reach", "carry", "after release")]
        mode_scores = np.concatenate([per[i] for i in ids])
        assert sum(p["pairs"] for p in phases) == len(mode_scores)
        assert sum(p["pairs"] * p["mean_score"] for p in phases) / len(mode_scores) == pytest.approx(mode_scores.mean())
    assert ph["toss"]["trajectory_mean"] == pytest.approx((9 / 5 + 24 / 4) / 2)
    assert len(phase_table(ph)) == 4
    phase_plot(tmp_path / "p.png", train, scores, meta, window=3)
    assert (tmp_path / "p.png").stat().st_size > 0
    from qoq.indexer.errors import InvalidInput

    with pytest.raises(InvalidInput, match="per-pair values for"):
        by_phase(train, scores[:-1], meta)


def test_validation_rollouts_come_from_initialisations_no_method_is_evaluated_on():
    """The rollouts-as-validation policy was evaluated on the very episodes that chose its data."""
    from types import SimpleNamespace

    from qoq.eval.experiment import PaperConfig, Runner

    r = SimpleNamespace(cfg=PaperConfig(rollouts=50))
    evaluated = {x for s in range(5) for x in Runner.rollout_seeds(r, s)}
    validation = set(Runner.rollout_seeds(r, 0, validation=True))
    assert len(evaluated) == 250 and len(validation) == 50 and not validation & evaluated


def test_eval_paper_and_make_paired_write_only_into_their_own_folders_and_stop_on_sigterm(tmp_path, monkeypatch,
                                                                                            capsys):
    """eval paper replaced a user's results.md and plots and deleted a user's data/stats.json; make-paired
    deleted a user's NAME_stats.json; SIGTERM left the rollout workers running (~1 GB each; a review)."""
    import os
    import signal
    import time

    pytest.importorskip("robosuite")
    from qoq.cli.main import main
    from qoq.eval import experiment
    from qoq.eval.paired import write_paired
    from qoq.indexer.errors import InvalidInput

    user = tmp_path / "user"
    (user / "data").mkdir(parents=True)
    (user / "results.md").write_text("MY NOTES")
    (user / "data" / "stats.json").write_text('{"mine": 1}')
    tiny = ["--seeds", "1", "--pairs", "2", "--validation", "1", "--rollouts", "1", "--train-steps", "5"]
    assert main(["eval", "paper", "--out", str(user), *tiny]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (user / "results.md").read_text() == "MY NOTES" and (user / "data" / "stats.json").exists()
    with pytest.raises(InvalidInput, match="is not the stats of a recording"):
        write_paired(user / "data", 1, 1)
    assert (user / "data" / "stats.json").read_text() == '{"mine": 1}'
    (tmp_path / "foo_stats.json").write_text('{"my": "own stats"}')
    assert main(["eval", "make-paired", "--pairs", "1", "--validation", "1", "--out", str(tmp_path / "foo.zarr")]) == 2
    assert (tmp_path / "foo_stats.json").read_text() == '{"my": "own stats"}'
    closed = []

    def run(self):  # stands for a run whose rollouts are under way when SIGTERM comes
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(10)
        finally:
            closed.append(True)  # (Runner.run closes its rollout pool in a finally)
    monkeypatch.setattr(experiment.Runner, "run", run)
    t0 = time.perf_counter()
    assert main(["eval", "paper", "--out", str(tmp_path / "new"), *tiny]) == 143
    assert closed == [True] and time.perf_counter() - t0 < 8
    assert (tmp_path / "new" / experiment.PAPER_MARKER).is_file()


def test_a_paper_folder_is_checked_before_anything_in_it_goes(tmp_path):
    """Results were deleted before write_paired's own checks refused a user's data/stats.json; a clone of a
    committed run (its stats.json, not its gitignored stores) trusted the stats and failed on the missing
    stores; a run stopped before it recorded (empty data/, checkpoints/, plots/) was refused (a review)."""
    from qoq.eval.experiment import PaperConfig, Runner, check_paper_out
    from qoq.indexer.errors import InvalidInput

    out = tmp_path / "run"
    (out / "data").mkdir(parents=True)
    (out / "results.json").write_text(json.dumps({"training_id": "x", "methods": {}}))
    (out / "results.md").write_text("old")
    (out / "data" / "stats.json").write_text('{"mine": 1}')
    check_paper_out(out)
    with pytest.raises(InvalidInput, match="is not the stats of a recording"):
        Runner(PaperConfig(pairs=2, n_validation=1, seeds=1), out, progress=False).data()
    assert (out / "results.json").exists() and (out / "results.md").exists()
    stopped = tmp_path / "stopped"
    for sub in ("data", "checkpoints", "plots"):
        (stopped / sub).mkdir(parents=True)
    check_paper_out(stopped)
    stats = {"scripted_success_rate": 1.0, "demos_recorded": 4, "n_pairs": 2, "n_validation": 1, "seed": 0}
    clone = tmp_path / "clone"
    (clone / "data").mkdir(parents=True)
    (clone / "data" / "stats.json").write_text(json.dumps(stats))
    (clone / "plots").mkdir()
    (clone / "plots" / "score_by_phase.png").write_bytes(b"old")  # diagnose's plot of the old recording
    import qoq.eval.experiment as experiment

    calls = []
    experiment.write_paired, real = (lambda *a, **kw: calls.append(a) or (_ for _ in ()).throw(RuntimeError("stop"))), \
        experiment.write_paired
    try:
        with pytest.raises(RuntimeError, match="stop"):  # records again: the stores are not there
            Runner(PaperConfig(pairs=2, n_validation=1, seeds=1), clone, progress=False).data()
    finally:
        experiment.write_paired = real
    assert len(calls) == 1 and not (clone / "plots" / "score_by_phase.png").exists()


def test_a_second_run_into_a_folder_being_written_is_refused_naming_the_first(tmp_path, capsys):
    """Two eval paper runs into one folder interleaved their files (the last writer's results.json beside the
    first's plots); diagnose beside a paper run read a half-written folder."""
    import os

    from qoq.cli.main import main
    from qoq.eval.folders import hold_folder

    out = tmp_path / "run"
    paper = ["eval", "paper", "--out", str(out), "--pairs", "2", "--validation", "1", "--seeds", "1"]
    from qoq.eval.experiment import check_paper_out

    check_paper_out(out)  # (what the first run did before it took the lock)
    with hold_folder(out):
        assert main(paper) == 2
        assert f"--out {out} is being written by another qoq eval run (pid {os.getpid()})" in capsys.readouterr().err
        assert main(["eval", "diagnose", "--results", str(out)]) == 2
        assert "--results" in capsys.readouterr().err
    assert not (out / "data").exists()  # (refused before the run made its folders)
    with hold_folder(out):  # released: taken again
        pass


def test_an_aborted_rollout_pool_stops_its_workers_at_once():
    """A stop (SIGTERM, Ctrl-C, an error) waited for every rollout chunk already handed to a worker -- tens of
    seconds, long enough for a supervisor's SIGKILL to orphan the workers (found by a review)."""
    import multiprocessing as mp
    import os
    import time
    from concurrent.futures import ProcessPoolExecutor

    from qoq.eval.rollout import RolloutPool

    pool = RolloutPool.__new__(RolloutPool)  # (a pool of sleeping workers stands for one mid-rollout)
    pool.workers, pool._pool = 2, ProcessPoolExecutor(2, mp_context=mp.get_context("spawn"))
    for _ in range(4):
        pool._pool.submit(time.sleep, 20)
    deadline = time.time() + 30
    while len(pool._pool._processes) < 2 and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)  # (the workers have taken their chunks)
    pids = list(pool._pool._processes)
    t0 = time.perf_counter()
    pool.close(abort=True)
    assert time.perf_counter() - t0 < 5
    time.sleep(0.5)

    def running(pid: int) -> bool:
        try:
            return "zombie" not in open(f"/proc/{pid}/status").read()
        except OSError:
            return False
    assert not [p for p in pids if running(p)]


def test_each_seed_of_a_paper_run_has_its_own_projection(tmp_path):
    """Every seed's index used OPORP seed 0, so the seeds' spread left out the projection's (the methodology
    review); the all-data index of seed s is projected with seed s."""
    from qoq.eval.experiment import PaperConfig, Runner
    from server_fixtures import build_artefacts

    artefacts = build_artefacts(tmp_path / "art")
    runner = Runner(PaperConfig(policy="mlp", proj_dim=64, pairs=2, n_validation=1, seeds=2), tmp_path / "run",
                    progress=False)
    val = artefacts.trajectories[:1]
    e0, e2 = runner.engine(artefacts.checkpoint, val), runner.engine(artefacts.checkpoint, val, seed=2)
    assert (e0.featurizer.config.projector.seed, e2.featurizer.config.projector.seed) == (0, 2)
    train = artefacts.trajectories[2:4]
    assert not np.allclose(e0.score(train)["max"][0], e2.score(train)["max"][0])
