"""Bad flags, paths and archives give one clear error (exit 2), never a traceback, a silently different
action or a deleted folder."""
from __future__ import annotations

import shutil
import socket
import subprocess
import sys

import h5py
import numpy as np
import pytest
import zarr

from qoq.cli.main import main
from qoq.indexer.engine import Engine
from qoq.indexer.storage import write_zarr
from server_fixtures import InProcess, artefacts  # noqa: F401

BAD_FLAGS = [
    (["serve", "--index", "i", "--store", "s", "--insecure", "--port", "-5"], "a port is 0..65535"),
    (["serve", "--index", "i", "--store", "s", "--insecure", "--port", "99999"], "a port is 0..65535"),
    (["serve", "--index", "i", "--store", "s", "--insecure", "--max-batch", "0"], "must be >= 1"),
    (["serve", "--index", "i", "--store", "s", "--insecure", "--workers", "0"], "must be >= 1"),
    (["serve", "--index", "i", "--store", "s", "--insecure", "--budget", "-1"], "must be >= 0"),
    (["stream", "--server", "x:1", "--archive", "a", "--stations", "0"], "must be >= 1"),
    (["stream", "--server", "x:1", "--archive", "a", "--limit", "-2"], "must be >= 1"),
    (["stream", "--server", "x:1", "--archive", "a", "--hz", "nan"], "want a finite number"),
    (["stream", "--server", "x:1", "--archive", "a", "--hz", "-5"], "must be >= 0"),
    (["top", "--server", "x:1", "--watch", "-1"], "must be > 0"),
    (["top", "--server", "x:1", "-n", "-1"], "must be >= 0"),
    (["train", "--archive", "a", "--out", "p.pt", "--steps", "0"], "must be >= 1"),
    (["train", "--archive", "a", "--out", "p.pt", "--lr", "nan"], "want a finite number"),
    (["train", "--archive", "a", "--out", "p.pt", "--history", "abc"], "want an integer"),
    (["rank", "--index", "i", "--archive", "a", "--out", "r.csv", "--batch-size", "0"], "must be >= 1"),
    (["train", "--archive", "a", "--out", "p.pt", "--seed", "-1"], "a seed is 0..2^63-1"),  # (tracebacks: a review)
    (["demo", "--seed", "100000000000000000000"], "a seed is 0..2^63-1"),
    (["eval", "diagnose", "--results", "r", "--retrain-seeds", "0", "100000000000000000000"], "a seed is 0..2^63-1"),
    (["eval", "make-paired", "--out", "x.zarr", "--seed", "-3"], "a seed is 0..2^63-1"),
    (["index", "build", "--policy", "mlp", "--checkpoint", "c", "--validation", "v", "--out", "o", "--seed",
      "99999999999999999999"], "a seed is 0..2^63-1"),
    (["demo", "--stations", "0"], "must be >= 1"),
    (["eval", "paper", "--proj-dim", "-3"], "k must be >= 1"),  # (a traceback after recording and training)
    (["index", "build", "--policy", "mlp", "--checkpoint", "c", "--validation", "v", "--out", "o", "--proj-dim", "0"],
     "k must be >= 1"),
    (["eval", "paper", "--ks", "256,0"], "k must be >= 1"),
]


@pytest.mark.parametrize("argv, message", BAD_FLAGS, ids=[" ".join(a[:1] + a[-2:]) for a, _ in BAD_FLAGS])
def test_bad_flag_values_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_eval_budget_above_the_training_demos_is_refused_before_recording(tmp_path, capsys):
    """It was clipped silently to the training set (every method then kept all data)."""
    assert main(["eval", "paper", "--out", str(tmp_path / "r"), "--pairs", "3", "--budget", "7"]) == 2
    assert "--budget 7 is more than the 6 training demos" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_eval_paper_refuses_a_policy_it_cannot_build_before_recording(tmp_path, capsys):
    """--width 18 (not a multiple of the transformer's 4 heads) was refused after every demo was recorded
    (minutes at the default --pairs; found by a review), where qoq demo refuses it at once."""
    pytest.importorskip("robosuite")
    assert main(["eval", "paper", "--out", str(tmp_path / "r"), "--pairs", "1", "--width", "18"]) == 2
    assert "must be a multiple of its 4 attention heads" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()  # nothing recorded, no folder made
    run = tmp_path / "run"  # an earlier run's folder: its diagnosis went with a refused flag (the review of the diff)
    run.mkdir()
    for name, text in (("results.json", '{"config": {}}'), ("diagnosis.md", "# d"), ("diagnosis.json", "{}")):
        (run / name).write_text(text)
    assert main(["eval", "paper", "--out", str(run), "--pairs", "1", "--width", "18"]) == 2
    assert sorted(p.name for p in run.iterdir()) == ["diagnosis.json", "diagnosis.md", "results.json"]


def test_paper_and_demo_refuse_a_k_over_the_gradient_size_before_recording(tmp_path, capsys, monkeypatch):
    """--proj-dim 1e9 ended in an 808 GiB allocation (a traceback, exit 1) after the recording and training, and
    --ks 64,1e8 in seed 0's ablation, after its rollouts (a user walkthrough); qoq index build refused it at once."""
    pytest.importorskip("robosuite")
    from qoq.eval import experiment

    for cmd in (["eval", "paper", "--pairs", "1", "--proj-dim", "999999999"],
                ["eval", "paper", "--pairs", "1", "--ks", "64,99999999"], ["demo", "--proj-dim", "999999999"]):
        assert main(cmd + ["--out", str(tmp_path / "r")]) == 2
        flag = "--ks:" if "--ks" in cmd else "--proj-dim"
        assert f"{flag} 99999999" in capsys.readouterr().err and not (tmp_path / "r").exists()
    ran = []
    monkeypatch.setattr(experiment, "Runner", lambda cfg, *a, **kw: ran.append(cfg) or sys.exit(0))
    with pytest.raises(SystemExit):  # a small policy: the default ks over its gradient size are left out, noted
        main(["eval", "paper", "--pairs", "1", "--policy", "mlp", "--width", "16", "--proj-dim", "256",
              "--out", str(tmp_path / "r")])
    assert ran[0].ablation_ks == (None,) and ran[0].proj_dim == 256
    assert "leaves out the default ks over the policy's 782 gradient parameters" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the default k over it: the exact gradients, as index build takes them
        main(["eval", "paper", "--pairs", "1", "--policy", "mlp", "--width", "16", "--ks", "none",
              "--out", str(tmp_path / "r")])
    assert ran[1].proj_dim is None and "782 gradient parameters, not more than the default k = 8192" \
        in capsys.readouterr().err


def test_outputs_never_replace_a_folder_that_is_not_theirs(artefacts, tmp_path, capsys):
    """Checked before any work. `index build --out` and `import DST` replaced any existing path (a project folder, the
    checkpoint file, the folder holding the source archive)."""
    victim = tmp_path / "project"
    (victim / "src").mkdir(parents=True)
    (victim / "src" / "notes.txt").write_text("important")
    build = ["index", "build", "--policy", "mlp", "--checkpoint", str(artefacts.checkpoint), "--validation",
             str(artefacts.archive), "--proj-dim", "64", "--out"]
    assert main(build + [str(victim)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("qoq index build: error:")  # (a two-word command is named whole)
    assert "is not a QoQ index" in err and (victim / "src" / "notes.txt").read_text() == "important"
    ckpt = tmp_path / "policy.pt"
    ckpt.write_bytes(artefacts.checkpoint.read_bytes())
    assert main(build + [str(ckpt)]) == 2 and "is a file" in capsys.readouterr().err and ckpt.is_file()
    assert main(build + [str(tmp_path / "ix")]) == 0 and main(build + [str(tmp_path / "ix")]) == 0  # an index: replaced
    capsys.readouterr()

    (victim / "index.json").write_text('{"name": "a web project"}')  # a manifest that is not QoQ's
    assert main(build + [str(victim)]) == 2 and "is not a QoQ index" in capsys.readouterr().err

    proj = tmp_path / "proj"  # a QoQ store, with the source archive put inside it
    write_zarr(proj, artefacts.trajectories[:1])
    src = proj / "demos.hdf5"
    with h5py.File(src, "w") as f:
        f.create_dataset("data/demo_0/obs/state", data=np.ones((4, 3)))
        f.create_dataset("data/demo_0/actions", data=np.ones((4, 2)))
    assert main(["import", str(src), str(proj)]) == 2
    assert "is inside" in capsys.readouterr().err and src.is_file()
    assert main(["import", str(src), str(victim)]) == 2
    assert "not a zarr store" in capsys.readouterr().err and (victim / "src" / "notes.txt").exists()
    theirs = tmp_path / "theirs.zarr"  # a user's own dataset (not written by QoQ)
    zarr.open_group(str(theirs), mode="w").create_array("data/obs", data=np.ones((2, 3)))
    assert main(["import", str(src), str(theirs)]) == 2 and "not a zarr store written by QoQ" in capsys.readouterr().err
    assert main(["import", str(src), str(tmp_path / "out.zarr")]) == 0 and main(["import", str(src), str(tmp_path / "out.zarr")]) == 0


def test_a_pair_store_goes_only_where_a_store_may_be(artefacts, tmp_path):
    """--store wrote into any folder (a project folder, a dataset, the index itself -- which the next
    `qoq index build --out` then replaced whole, store included); qoq demo deleted DIR/store whatever it
    held. A new, empty or store folder (one that died before its first commit too) is taken."""
    from qoq.indexer.errors import InvalidInput
    from qoq.server.core import LiveScorer
    from qoq.server.store import PairStore

    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "notes.txt").write_text("important")
    data = write_zarr(tmp_path / "data.zarr", artefacts.trajectories[:1])
    for where, msg in ((proj, "is not a QoQ pair store"), (data, "is not a QoQ pair store"),
                       (artefacts.index, "is not a QoQ pair store"), (proj / "notes.txt", "is a file")):
        with pytest.raises(InvalidInput, match=msg):
            PairStore(where, "h", 4)
    assert sorted(p.name for p in proj.iterdir()) == ["notes.txt"] and not (artefacts.index / "state.json").exists()
    other = tmp_path / "other"  # another tool's state.json: refused before a lock file is left in it
    other.mkdir()
    (other / "state.json").write_text('{"app": "other"}')
    with pytest.raises(InvalidInput, match="is not a QoQ pair store"):
        PairStore(other, "h", 4)
    assert sorted(p.name for p in other.iterdir()) == ["state.json"]
    from qoq.indexer.errors import CorruptArtefact

    for junk in ("[1, 2]", "42"):  # valid JSON that is no object: a TypeError / AttributeError traceback
        (other / "state.json").write_text(junk)
        with pytest.raises(CorruptArtefact, match="not a JSON object"):
            PairStore(other, "h", 4)
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "serve", "--index", str(artefacts.index), "--store",
                        str(artefacts.index), "--insecure", "--port", "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and f"--store {artefacts.index} is inside the index" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    early = tmp_path / "early"  # a store that died before its first commit: the lock and the zarr group only
    early.mkdir()
    (early / "lock").write_text("")
    (early / "pairs.zarr").mkdir()
    (tmp_path / "empty").mkdir()
    for ok in (early, tmp_path / "empty", tmp_path / "new"):
        LiveScorer(Engine.load(artefacts.index), str(ok)).close()
        LiveScorer(Engine.load(artefacts.index), str(ok)).close()  # and reopened: a store now
    runs = tmp_path / "runs"  # the folder holding the user's index: the store would take it for its own snapshot
    shutil.copytree(artefacts.index, runs / "index")
    with pytest.raises(InvalidInput, match="is not a QoQ pair store"):
        PairStore(runs, "h", 4)
    (tmp_path / "new" / "state.json").unlink()  # a store that died between its first snapshot and commit
    LiveScorer(Engine.load(artefacts.index), str(tmp_path / "new")).close()


def test_qoq_demo_refuses_to_replace_what_it_did_not_write(tmp_path, capsys):
    pytest.importorskip("robosuite")  # (without the sim extra qoq demo exits 3 before any check)
    demo = tmp_path / "demo"
    (demo / "store").mkdir(parents=True)
    (demo / "store" / "important.txt").write_text("precious")
    assert main(["demo", "--out", str(demo)]) == 2  # refused before anything is recorded
    assert (demo / "store" / "important.txt").read_text() == "precious" and not (demo / "data").exists()
    assert main(["demo", "--out", str(tmp_path / "demo2"), "--width", "6"]) == 2
    assert "attention heads" in capsys.readouterr().err and not (tmp_path / "demo2" / "data").exists()


def test_qoq_demo_writes_only_into_a_new_empty_or_earlier_demo_folder(tmp_path, capsys):
    """A folder holding files named as the demo's outputs (policy.pt, server.log, report/, store/ with any
    state.json) was written into: the user's files overwritten, store/ deleted (found by a review). A file
    named report was found only after all the work; a server left running by a killed demo had its store
    deleted under it."""
    pytest.importorskip("robosuite")
    from qoq.eval.demo import MARKER

    proj = tmp_path / "proj"
    (proj / "store").mkdir(parents=True)
    (proj / "store" / "state.json").write_text('{"app": "other"}')
    (proj / "policy.pt").write_text("MY CHECKPOINT")
    assert main(["demo", "--out", str(proj)]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (proj / "policy.pt").read_text() == "MY CHECKPOINT" and (proj / "store" / "state.json").exists()
    assert sorted(p.name for p in proj.iterdir()) == ["policy.pt", "store"]
    (tmp_path / "afile").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "afile")]) == 2 and "is a file, not a folder" in capsys.readouterr().err
    earlier = tmp_path / "earlier"  # an earlier demo's folder: taken, but not with a file where report/ goes
    earlier.mkdir()
    (earlier / MARKER).write_text("{}")
    (earlier / "report").write_text("x")
    assert main(["demo", "--out", str(earlier)]) == 2 and "is a file where qoq demo writes a folder" in capsys.readouterr().err
    (earlier / "report").unlink()
    (earlier / "store").mkdir()
    (earlier / "store" / "state.json").write_text('{"format": "qoq.pair_store/3"}')
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR | "
                               "os.O_CREAT); fcntl.flock(fd, fcntl.LOCK_EX); os.write(fd, b'4242'); print('held', "
                               "flush=True); time.sleep(60)", str(earlier / "store" / "lock")], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main(["demo", "--out", str(earlier)]) == 2
        assert "held by a running qoq serve (pid 4242" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert (earlier / "store" / "state.json").exists() and not (earlier / "data").exists()


def test_training_that_cannot_work_is_refused_and_writes_no_checkpoint(artefacts, tmp_path, capsys):
    """--lr 1e9 trained to a NaN loss, exited 0 and wrote a checkpoint whose index build then blamed the
    data; a transformer width that its 4 heads do not divide was a reshape traceback (in qoq demo,
    after recording the demos)."""
    train = ["train", "--archive", str(artefacts.archive), "--out", str(tmp_path / "p.pt"), "--steps", "50"]
    assert main(train + ["--policy", "mlp", "--width", "16", "--lr", "1e9"]) == 2
    err = capsys.readouterr().err
    assert "training diverged: the loss became" in err and "lower the learning rate, --lr 1e+09" in err
    assert main(train + ["--policy", "transformer", "--width", "6"]) == 2
    assert "must be a multiple of its 4 attention heads" in capsys.readouterr().err
    assert not (tmp_path / "p.pt").exists()


def test_train_replaces_only_a_checkpoint_it_wrote(artefacts, tmp_path, capsys):
    """``qoq train --out notes.txt`` replaced the user's file with a checkpoint."""
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    train = ["train", "--archive", str(artefacts.archive), "--policy", "mlp", "--width", "16", "--steps", "5", "--out"]
    assert main(train + [str(notes)]) == 2
    assert "exists and is not a checkpoint qoq train wrote" in capsys.readouterr().err
    assert notes.read_text() == "my notes"
    ck = tmp_path / "p.pt"
    assert main(train + [str(ck)]) == 0 and main(train + [str(ck)]) == 0  # (its own checkpoint is replaced)


def test_training_refuses_values_near_the_end_of_float32_naming_where(tmp_path, capsys):
    """3e38 is finite float32: a column of +-3e38 trained to a NaN loss blamed on the learning rate, one such
    value trained without a word (its column normalised to nothing) and qoq rank then refused the archive."""
    from conftest import synthetic_trajectories

    ckpt = tmp_path / "p.pt"
    for where, value, said in (("obs", 3e38, "obs column 1 holds 3e+38 at step 2"),
                               ("action", -2e31, "action column 0 holds -2e+31 at step 2")):
        trajs = synthetic_trajectories(3, t=6, obs_dim=3)
        getattr(trajs[1], where)[2:, 1 if where == "obs" else 0] = value * np.array([1, -1, 1, -1])
        write_zarr(tmp_path / f"{where}.zarr", trajs)
        assert main(["train", "--archive", str(tmp_path / f"{where}.zarr"), "--policy", "mlp", "--out", str(ckpt),
                     "--steps", "5", "--width", "8"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"qoq train: error: trajectory demo_1: {said}" in err, err
        assert "training takes |values| up to 1e+30 (float32 ends at 3.4e+38" in err and "learning rate" not in err
        assert not ckpt.exists()
    trajs = synthetic_trajectories(3, t=6, obs_dim=3)
    trajs[1].obs[2, 1] = 1e29  # (large, within the limit: trained)
    write_zarr(tmp_path / "ok.zarr", trajs)
    assert main(["train", "--archive", str(tmp_path / "ok.zarr"), "--policy", "mlp", "--out", str(ckpt),
                 "--steps", "5", "--width", "8"]) == 0 and ckpt.exists()
    # pair-wise curation drops a pair: its action is not trained on (its obs still make kept pairs' windows)
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.policies import build
    from qoq.indexer.train import TrainConfig, train_policy

    trajs = synthetic_trajectories(2, t=6, obs_dim=3)
    trajs[1].action[4, 0] = 5e35
    masks = [np.ones(6, bool), np.arange(6) != 4]
    policy = build("mlp", obs_dim=3, action_dim=2, hidden=8)
    train_policy(policy, trajs, TrainConfig(steps=2), progress=False, pair_masks=masks)
    with pytest.raises(InvalidInput, match="action column 0 holds 5e\\+35 at step 4"):
        train_policy(policy, trajs, TrainConfig(steps=2), progress=False)
    trajs[1].action[4, 0] = 0
    trajs[0].context = np.zeros((3, 3), np.float32)
    trajs[0].context[1, 2] = -1e33  # (an observation before the cut: a row, not a step)
    with pytest.raises(InvalidInput, match="context column 2 holds -1e\\+33 at row 1;"):
        train_policy(policy, trajs, TrainConfig(steps=2), progress=False)


def test_small_misuses_get_plain_answers(artefacts, tmp_path, capsys):
    """--out naming a folder failed only at the final rename (after the work) and left a temp file;
    a --checkpoint that does not exist was 'missing (pass --checkpoint)'; a garbage checkpoint got
    torch's page of advice to load it with weights_only=False; k at or above the gradient size does
    not compress, and now says so."""
    (tmp_path / "dir").mkdir()
    assert main(["train", "--archive", str(artefacts.archive), "--policy", "mlp", "--out", str(tmp_path / "dir")]) == 2
    assert "is a directory: give the path of a file" in capsys.readouterr().err
    rank = ["rank", "--index", str(artefacts.index), "--archive", str(artefacts.archive)]
    assert main(rank + ["--out", str(tmp_path / "dir")]) == 2 and "is a directory" in capsys.readouterr().err
    assert list((tmp_path / "dir").iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["dir"]
    assert main(rank + ["--out", str(tmp_path / "r.csv"), "--checkpoint", str(tmp_path / "gone.pt")]) == 2
    assert f"checkpoint {tmp_path / 'gone.pt'}: no such file" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_text("garbage")
    build = ["index", "build", "--policy", "mlp", "--validation", str(artefacts.archive), "--out", str(tmp_path / "ix")]
    assert main(build + ["--checkpoint", str(tmp_path / "junk.pt")]) == 2
    err = capsys.readouterr().err
    assert "not a readable QoQ checkpoint (not a file of tensors alone" in err and "weights_only" not in err
    # a k above the gradient's dim only adds empty bins (--proj-dim 1e9 ended in a 447 GiB allocation): refused
    # before any work; k equal to it is a signed permutation (noted)
    assert main(build + ["--checkpoint", str(artefacts.checkpoint), "--proj-dim", "64"]) == 0
    import re

    out, err = capsys.readouterr()
    d = int(re.search(r"(\d+) gradient parameters", out).group(1))
    assert "--proj-dim 64 is small" in err and "1/sqrt(k) = 0.12" in err  # (--proj-dim 1 was taken silently)
    assert main(build + ["--checkpoint", str(artefacts.checkpoint), "--proj-dim", str(d + 1)]) == 2
    assert f"--proj-dim {d + 1} exceeds the {d} gradient parameters" in capsys.readouterr().err
    assert main(build + ["--checkpoint", str(artefacts.checkpoint), "--proj-dim", "1000000000"]) == 2
    capsys.readouterr()
    assert main(build + ["--checkpoint", str(artefacts.checkpoint), "--proj-dim", str(d)]) == 0
    err = capsys.readouterr().err
    assert "OPORP does not compress them here" in err and "is small" not in err
    assert d < 8192  # the default k, not chosen by the user, is not refused for it (a small policy's index built)
    assert main(build + ["--checkpoint", str(artefacts.checkpoint)]) == 0  # (its 8192 bins held d values, the
    assert "scoring with the exact gradients" in capsys.readouterr().err  # rest empty: 6x slower than k=512)
    from qoq.indexer.index import ValidationIndex

    exact = ValidationIndex.load(tmp_path / "ix")
    assert exact.dim == d


def test_a_closed_stdout_is_a_quiet_exit():
    """`qoq top | head -1` printed 'error: [Errno 32] Broken pipe' (or a traceback)."""
    prog = ("import os, sys\nr, w = os.pipe()\nos.close(r)\nos.dup2(w, 1)\n"  # stdout: a pipe nobody reads
            "from qoq.cli import offline\noffline.cmd_rank = lambda a: [print('x' * 100) for _ in range(10000)] and 0\n"
            "from qoq.cli.main import main\n"
            "sys.exit(main(['rank', '--index', 'i', '--archive', 'a', '--out', 'o.csv']))\n")
    r = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stderr == "", r.stderr


def test_serve_start_up_errors_are_one_line(artefacts, tmp_path):
    """A port in use and an unreadable tokens file: `qoq serve: error: ...`, exit 2, no traceback
    (neither the server's nor its featurizer child's)."""
    def serve(*extra, store="store"):
        return subprocess.run([sys.executable, "-m", "qoq.cli", "serve", "--index", str(artefacts.index), "--store",
                               str(tmp_path / store), *extra], capture_output=True, text=True, timeout=120)

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        r = serve("--port", str(busy.getsockname()[1]), "--insecure", "--featurizer-process", "on")
    assert r.returncode == 2 and "cannot bind 127.0.0.1:" in r.stderr and "Traceback" not in r.stderr, r.stderr
    tokens = tmp_path / "tokens"
    tokens.write_bytes(b"\xff\xfe station tok\n")
    r = serve("--port", "0", "--insecure", "--tokens", str(tokens), store="store2")
    assert r.returncode == 2 and "not a text file" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "store2").exists()  # refused before the store was opened


def _hdf5(path, demos):
    with h5py.File(path, "w") as f:
        for name, obs, act in demos:
            for k, v in obs.items():
                f.create_dataset(f"data/{name}/obs/{k}", data=v)
            f.create_dataset(f"data/{name}/actions", data=act)
    return path


def test_stream_refuses_archives_it_would_misread_and_stops_when_no_demo_can_pass(artefacts, tmp_path, capsys):
    from qoq.client.archive import ArchiveError, read_demos

    act = np.zeros((5, 2), np.float32)
    keys = _hdf5(tmp_path / "keys.hdf5", [("demo_0", {"a": np.ones((5, 3)), "g": np.ones((5, 2))}, act),
                                          ("demo_1", {"a": np.ones((5, 3)), "o": np.ones((5, 2))}, act)])
    with pytest.raises(ArchiveError, match="low-dimensional keys"):
        read_demos(keys)
    assert [d[1].shape for d in read_demos(keys, ["a"])] == [(5, 3), (5, 3)]
    with pytest.raises(ArchiveError, match="rows differ"):
        read_demos(_hdf5(tmp_path / "rows.hdf5", [("demo_0", {"s": np.ones((3, 3))}, act)]))
    (tmp_path / "text.hdf5").write_text("not hdf5")
    with pytest.raises(ArchiveError, match="not a readable hdf5"):
        read_demos(tmp_path / "text.hdf5")
    root = zarr.open_group(str(tmp_path / "dup.zarr"), mode="w")
    root.create_array("data/obs", data=np.ones((6, 3), np.float32))
    root.create_array("data/action", data=np.ones((6, 2), np.float32))
    root.create_array("meta/episode_ends", data=np.array([3, 6]))
    ids = root.create_array("meta/trajectory_id", shape=(2,), dtype=str)
    ids[:] = np.array(["x", "x"], dtype=object)
    with pytest.raises(ArchiveError, match="appears twice"):
        read_demos(tmp_path / "dup.zarr")
    zarr.open_group(str(tmp_path / "nometa.zarr"), mode="w").create_array("data/obs", data=np.ones((2, 2)))
    assert main(["stream", "--server", "127.0.0.1:1", "--archive", str(tmp_path / "nometa.zarr")]) == 2
    assert "not a ReplayBuffer-layout store" in capsys.readouterr().err

    tokens = tmp_path / "tokens"
    tokens.write_text("station tok\n")
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), client_token="tok")
    try:
        wrong = _hdf5(tmp_path / "wrongdim.hdf5", [("demo_0", {"s": np.ones((5, 9))}, act)])
        assert main(["stream", "--server", s.addr, "--token", "tok", "--archive", str(wrong)]) == 2
        assert "obs dim [9] but the server's index takes 5" in capsys.readouterr().err
        assert main(["stream", "--server", s.addr, "--archive", str(artefacts.archive), "--hz", "0"]) == 2
        err = capsys.readouterr().err
        assert "server answered UNAUTHENTICATED" in err and "Traceback" not in err
        assert main(["stream", "--server", s.addr, "--token", "tok", "--archive", str(artefacts.archive),
                     "--hz", "0", "--quiet"]) == 0
        assert main(["stream", "--server", s.addr, "--token", "tok", "--archive", str(artefacts.archive),
                     "--hz", "0", "--quiet", "--limit", "2"]) == 0  # a replay of stored demos says so
        out = capsys.readouterr().out
        n = sum(len(t) for t in artefacts.trajectories[:2])
        assert f"{n} pairs from 2 of 2 demos" in out and f"all {n} pairs were already stored" in out
        # a rerun after a stopped one: part stored before, part new (it said "a replay of stored demos")
        for limit in ("1", "2"):
            assert main(["stream", "--server", s.addr, "--token", "tok", "--archive", str(artefacts.archive),
                         "--hz", "0", "--quiet", "--limit", limit, "--prefix", "again_"]) == 0
        out = capsys.readouterr().out
        n0, n1 = (len(t) for t in artefacts.trajectories[:2])
        assert f"{n0} of those pairs were already stored (sent before" in out and f"and {n1} were new" in out
    finally:
        s.close()


def test_stream_stops_when_no_demo_can_pass(artefacts, tmp_path, capsys):
    """A server whose positive set is empty refuses every pair (FAILED_PRECONDITION): one error, the
    other demos are not sent (each used to print its own five-line gRPC dump)."""
    from qoq.indexer.config import ProjectorConfig
    from qoq.indexer.engine import Engine

    Engine.create("mlp", artefacts.checkpoint, projector=ProjectorConfig(256)).save(tmp_path / "empty_ix")
    s = InProcess(tmp_path / "empty_ix", tmp_path / "store")
    try:
        assert main(["stream", "--server", s.addr, "--archive", str(artefacts.archive), "--stations", "1",
                     "--hz", "0", "--quiet"]) == 2
    finally:
        s.close()
    err = capsys.readouterr().err
    assert err.count("server answered FAILED_PRECONDITION") == 1, err
    assert f"qoq stream: {len(artefacts.trajectories) - 1} demos not started" in err


def test_client_tls_flags_that_do_not_go_together(artefacts, tmp_path, capsys):
    """A client certificate without its key aborted the process inside grpc (SIGABRT)."""
    from qoq.client import connect

    (tmp_path / "c.pem").write_text("x")
    with pytest.raises(ValueError, match="go together"):
        connect("127.0.0.1:1", client_cert=tmp_path / "c.pem", wait_ready=None)
    assert main(["top", "--server", "127.0.0.1:1", "--tls-cert", str(tmp_path / "c.pem")]) == 2
    assert "--tls-cert and --tls-key go together" in capsys.readouterr().err


def test_a_policy_factory_that_is_not_callable(artefacts, capsys):
    assert main(["index", "build", "--policy", "os:path", "--checkpoint", str(artefacts.checkpoint), "--validation",
                 str(artefacts.archive), "--out", "unused"]) == 2
    assert "not a callable factory" in capsys.readouterr().err
    # a factory that raises: its error, named, not a traceback (json.loads of a checkpoint path fails)
    assert main(["index", "build", "--policy", "json:loads", "--checkpoint", str(artefacts.checkpoint), "--validation",
                 str(artefacts.archive), "--out", "unused"]) == 2
    assert "policy factory 'json:loads' failed on" in capsys.readouterr().err


def test_terminate_as_interrupt_keeps_nohup_and_ignores_repeats():
    import os
    import signal

    from qoq.cli.interrupts import terminate_as_interrupt

    old_hup = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    old_term = signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(KeyboardInterrupt):
            with terminate_as_interrupt():
                assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN  # nohup's choice stays
                try:
                    os.kill(os.getpid(), signal.SIGTERM)
                    for _ in range(100):
                        pass
                finally:  # the clean-up: a second SIGTERM is ignored, not a second interrupt
                    assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
                    os.kill(os.getpid(), signal.SIGTERM)
        assert signal.getsignal(signal.SIGTERM) is old_term and signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, old_hup)


def test_stop_server_kills_a_server_that_ignores_sigterm_even_when_interrupted(tmp_path):
    import subprocess as sp

    from qoq.eval.demo import stop_server

    p = sp.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                  "print('up', flush=True); time.sleep(60)"], stdout=sp.PIPE, text=True, start_new_session=True)
    assert p.stdout.readline().strip() == "up"
    real = p.wait

    def interrupted(timeout=None):  # a second Ctrl-C during the clean-up's wait
        p.wait = real
        raise KeyboardInterrupt

    p.wait = interrupted
    with pytest.raises(KeyboardInterrupt):
        stop_server(p)
    assert p.poll() is not None  # killed all the same


def test_only_decode_errors_of_an_archive_read_as_corrupt(artefacts, monkeypatch):
    """A chunk that does not decode is DATA_LOSS; a bug or the machine's trouble is not dressed up as it."""
    import qoq.indexer.formats as formats
    from qoq.indexer.errors import CorruptArtefact

    for raised, expect in ((RuntimeError("zstd: invalid input"), CorruptArtefact), (AttributeError("a bug"), AttributeError),
                           (MemoryError(), MemoryError), (RecursionError(), RecursionError),
                           (OSError(24, "Too many open files"), OSError)):
        def reader(*a, **kw):
            raise raised

        monkeypatch.setattr(formats, "read_replay_buffer", reader)
        with pytest.raises(expect) as e:
            formats.read(artefacts.archive)
        assert (expect is CorruptArtefact) == isinstance(e.value, CorruptArtefact)


def test_outputs_that_are_an_input_or_inside_one_or_unwritable_are_refused_first(artefacts, tmp_path, capsys,
                                                                                      monkeypatch):
    """`rank --out train.hdf5` and `train --out train.hdf5` replaced the archive they read; `--scores-out`
    could replace a file of a LeRobot dataset; a failed write-back left --out written and a temp file
    behind; an unwritable `train --out` was a torch traceback after the whole run (found by a review)."""
    import os
    from pathlib import Path

    from qoq.indexer.storage import write_hdf5

    h5 = write_hdf5(tmp_path / "train.hdf5", artefacts.trajectories)
    before = h5.read_bytes()
    rank = ["rank", "--index", str(artefacts.index), "--archive", str(h5)]
    chunk = next(q for q in sorted((artefacts.archive / "data").rglob("*")) if q.is_file())
    zrank = ["rank", "--index", str(artefacts.index), "--archive", str(artefacts.archive)]
    for argv in (rank + ["--out", str(h5)], ["train", "--archive", str(h5), "--policy", "mlp", "--out", str(h5)],
                 rank + ["--out", str(artefacts.index / "r.csv")], zrank + ["--out", str(chunk)],
                 zrank + ["--out", str(artefacts.archive / "zarr.json")]):
        capsys.readouterr()
        assert main(argv) == 2, argv
        assert "an input of this command" in capsys.readouterr().err
    assert h5.read_bytes() == before
    # a new file in a dataset folder replaces nothing: `qoq rank --archive . --out ranking.csv` (was refused)
    assert main(zrank + ["--out", str(artefacts.archive / "ranking.csv")]) == 0
    (artefacts.archive / "ranking.csv").unlink()
    (tmp_path / "train.hdf5.qoq_scores.csv").mkdir()  # where --write-back goes
    assert main(rank + ["--out", str(tmp_path / "r.csv"), "--write-back"]) == 2
    assert not (tmp_path / "r.csv").exists() and not list(tmp_path.glob(".*.tmp"))
    (tmp_path / "train.hdf5.qoq_scores.csv").rmdir()
    assert main(rank + ["--out", str(tmp_path / "ok.csv"), "--write-back"]) == 0  # the archive's own write-back file
    assert (tmp_path / "train.hdf5.qoq_scores.csv").read_text() == (tmp_path / "ok.csv").read_text()
    # checked before the work by writing a probe (os.access says yes to root everywhere): /proc takes no
    # file, and a file cannot be a folder -- a rank ended after scoring in "No such file or directory:
    # '/proc/.r.csv.tmp'", a training in "File exists"
    capsys.readouterr()
    assert main(["train", "--archive", str(h5), "--policy", "mlp", "--out", "/proc/qoq/p.pt"]) == 2
    assert "/proc/qoq/p.pt: cannot write in /proc" in capsys.readouterr().err
    (tmp_path / "a.csv").write_text("x")
    assert main(["train", "--archive", str(h5), "--policy", "mlp", "--out", str(tmp_path / "a.csv" / "p.pt")]) == 2
    assert f"{tmp_path / 'a.csv'} is a file, not a folder" in capsys.readouterr().err
    assert main(rank + ["--out", "/proc/r.csv"]) == 2 and "cannot write in /proc" in capsys.readouterr().err
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", "c", "--validation", str(h5), "--out",
                 "/proc/ix"]) == 2 and "/proc/ix: cannot write in /proc" in capsys.readouterr().err


def test_a_checkpoint_that_cannot_be_written_is_an_os_error_and_leaves_no_temp_file(tmp_path, monkeypatch):
    import torch

    from qoq.indexer.policies import build, save_checkpoint

    def fail(*a, **k):
        raise RuntimeError("[enforce fail at inline_container.cc:747] . open file failed with strerror: Read-only")
    monkeypatch.setattr(torch, "save", fail)
    with pytest.raises(OSError, match="cannot write the checkpoint"):
        save_checkpoint(build("mlp", obs_dim=3, action_dim=2), tmp_path / "p.pt")
    assert list(tmp_path.iterdir()) == []


def test_rank_num_workers_without_ray_and_a_parquet_out(artefacts, tmp_path, capsys):
    """--num-workers without --engine ray was ignored without a word; --out r.parquet wrote CSV text."""
    rank = ["rank", "--index", str(artefacts.index), "--archive", str(artefacts.archive)]
    assert main(rank + ["--out", str(tmp_path / "r.csv"), "--num-workers", "3"]) == 2
    assert "--num-workers sets how Ray shares the work: it needs --engine ray" in capsys.readouterr().err
    assert main(rank + ["--out", str(tmp_path / "r.csv"), "--block-size", "4"]) == 2  # (also ignored, found by a review)
    assert "--block-size sets how Ray shares the work" in capsys.readouterr().err
    pq = pytest.importorskip("pyarrow.parquet")
    assert main(rank + ["--out", str(tmp_path / "r.parquet")]) == 0 and main(rank + ["--out", str(tmp_path / "r.csv")]) == 0
    t = pq.read_table(tmp_path / "r.parquet").to_pydict()
    rows = [line.split(",") for line in (tmp_path / "r.csv").read_text().splitlines()[1:]]
    assert t["trajectory_id"] == [r[0] for r in rows] and t["rank"] == [int(r[2]) for r in rows]


def test_index_build_refuses_a_negative_set_that_is_the_validation_set_and_a_lone_negative_split(artefacts,
                                                                                                  tmp_path, capsys):
    """--negative naming the --validation archive gave every pair the score 0 (the budget then kept ids in
    their order); --negative-filter-key without --negative was ignored (found by a review)."""
    build = ["index", "build", "--policy", "mlp", "--checkpoint", str(artefacts.checkpoint), "--validation",
             str(artefacts.archive), "--out", str(tmp_path / "ix")]
    assert main(build + ["--negative", str(artefacts.archive)]) == 2
    assert "is the --validation set itself" in capsys.readouterr().err
    assert main(build + ["--negative-filter-key", "bad"]) == 2
    assert "it needs --negative" in capsys.readouterr().err and not (tmp_path / "ix").exists()
    assert main(build + ["--layers", "head.*", "trnk.*"]) == 2  # a typo beside a glob that matches
    assert "['trnk.*'] matches no parameter" in capsys.readouterr().err and not (tmp_path / "ix").exists()
    from conftest import synthetic_trajectories

    # a negative set of other dims: refused naming it, before the positive set is featurized (it was found
    # after, as "trajectory demo_0: action dim 1", with both sets holding a demo_0)
    neg = write_zarr(tmp_path / "neg.zarr", synthetic_trajectories(2, act_dim=1))
    assert main(build + ["--negative", str(neg)]) == 2
    err = capsys.readouterr().err
    assert f"{neg}: trajectory demo_0: action dim 1, expected 2" in err and "positive validation" not in err, err
    assert not (tmp_path / "ix").exists()


def test_a_copy_of_the_validation_set_as_negative_is_refused_and_a_tied_ranking_is_noted(artefacts, tmp_path,
                                                                                          capsys):
    """A copy of the validation store passed the path check: every score 0, the ranking by id, printed as any
    other (a user walkthrough). A partial overlap is noted; a ranking whose scores all tie is noted."""
    from server_fixtures import synth

    from qoq.indexer.storage import read_archive, write_zarr

    val = read_archive(artefacts.archive)
    build = ["index", "build", "--policy", "mlp", "--checkpoint", str(artefacts.checkpoint), "--validation",
             str(artefacts.archive)]
    copy = write_zarr(tmp_path / "copy.zarr", val)
    assert main(build + ["--negative", str(copy), "--out", str(tmp_path / "ix")]) == 2
    assert "holds the demos of the --validation set" in capsys.readouterr().err
    assert not (tmp_path / "ix").exists()
    some = write_zarr(tmp_path / "some.zarr", val[:1] + synth(2, False, seed=5, prefix="fail"))
    assert main(build + ["--negative", str(some), "--out", str(tmp_path / "ix")]) == 0
    assert "1 of the 3 demos of --negative" in capsys.readouterr().err
    sub = write_zarr(tmp_path / "sub.zarr", val[:2])  # (a subset does not cancel: each side is weighted by its size)
    assert main(build + ["--negative", str(sub), "--out", str(tmp_path / "ix_sub")]) == 0
    assert "2 of the 2 demos of --negative" in capsys.readouterr().err
    rank = ["rank", "--index", str(tmp_path / "ix"), "--out", str(tmp_path / "r.csv"), "--archive"]
    assert main(rank + [str(artefacts.archive)]) == 0
    assert "every trajectory scored" not in capsys.readouterr().err
    import qoq.indexer.engine as engine
    from qoq.indexer.scoring import TrajectoryScore

    rank_of = engine.Engine.rank

    def tied(self, *a, **kw):
        ranking, pairs = rank_of(self, *a, **kw)
        return [TrajectoryScore(r.trajectory_id, 0.0, r.n_pairs, r.rank, r.selected) for r in ranking], pairs
    engine.Engine.rank = tied
    try:
        assert main(rank + [str(artefacts.archive)]) == 0
    finally:
        engine.Engine.rank = rank_of
    assert "every trajectory scored 0 (within 1e-6): the ranking tells them apart by id alone" \
        in capsys.readouterr().err


def test_replacing_a_store_checkpoint_or_index_says_so_and_an_hdf5_name_is_refused(artefacts, tmp_path, capsys):
    """qoq import over a recording's store dropped its success labels without a word; train --out and index build
    --out over earlier ones too (an index then refused the new checkpoint); import to x.hdf5 wrote a zarr folder
    named like an hdf5 file (a user walkthrough)."""
    from qoq.indexer.storage import write_hdf5, read_archive

    src = write_hdf5(tmp_path / "a.hdf5", read_archive(artefacts.archive))
    assert main(["import", str(src), str(tmp_path / "out.hdf5")]) == 2
    assert "not an hdf5 file: name it DIR.zarr" in capsys.readouterr().err and not (tmp_path / "out.hdf5").exists()
    dst = str(tmp_path / "s.zarr")
    assert main(["import", str(artefacts.archive), dst]) == 0 and "will replace" not in capsys.readouterr().err
    n = len(read_archive(artefacts.archive))
    assert main(["import", str(src), dst]) == 0
    assert f"note: {dst} is a QoQ store ({n} trajectories, with success labels): this import will replace it" \
        in capsys.readouterr().err
    train = ["train", "--archive", str(artefacts.archive), "--policy", "mlp", "--width", "16", "--steps", "5", "--out",
             str(tmp_path / "p.pt")]
    assert main(train) == 0 and "will replace" not in capsys.readouterr().err
    assert main(train) == 0 and "is an earlier checkpoint: this training will replace it" in capsys.readouterr().err
    build = ["index", "build", "--policy", "mlp", "--checkpoint", str(tmp_path / "p.pt"), "--validation",
             str(artefacts.archive), "--out", str(tmp_path / "ix")]
    assert main(build) == 0 and "will replace" not in capsys.readouterr().err
    assert main(build) == 0 and f"--out {tmp_path / 'ix'} is an earlier index" in capsys.readouterr().err


def test_an_error_during_a_progress_bar_starts_a_line_of_its_own(monkeypatch, capsys):
    """The error was printed on the bar's line (`...pair/s]qoq rank: error: ...`), found by a review."""
    from tqdm import tqdm

    import qoq.cli.offline as offline
    from qoq.indexer.errors import InvalidInput

    def fails(_a):
        bar = tqdm(total=10, desc="scoring")  # (alive in the traceback while the error is printed)
        bar.update(3)
        raise InvalidInput("bad thing")
    monkeypatch.setattr(offline, "cmd_rank", fails)
    assert main(["rank", "--index", "x", "--archive", "y", "--out", "z.csv"]) == 2
    err = capsys.readouterr().err
    assert "\nqoq rank: error: bad thing\n" in err and err.endswith("bad thing\n")


def test_an_output_inside_an_input_folder_is_refused(artefacts, tmp_path, capsys):
    """`qoq import t.zarr t.zarr/inner.zarr` wrote a store into the dataset it read (found by a review)."""
    src = write_zarr(tmp_path / "t.zarr", artefacts.trajectories[:2])
    assert main(["import", str(src), str(src / "inner.zarr")]) == 2
    assert "is inside" in capsys.readouterr().err and not (src / "inner.zarr").exists()
    build = ["index", "build", "--policy", "mlp", "--checkpoint", str(artefacts.checkpoint), "--validation", str(src)]
    assert main(build + ["--out", str(src / "ix")]) == 2
    assert "an input of this command" in capsys.readouterr().err and not (src / "ix").exists()
    assert not [p.name for p in src.iterdir() if p.name.startswith(".qoq-probe")]


def test_rank_out_in_capitals_and_obs_keys_with_spaces(artefacts, tmp_path):
    """`--out r.PARQUET` wrote CSV text; `--obs-keys "state, agent_pos"` looked for a key ' agent_pos'."""
    pq = pytest.importorskip("pyarrow.parquet")
    from qoq.cli.argtypes import obs_keys

    assert obs_keys(" state, agent_pos ,") == ["state", "agent_pos"] and obs_keys(" , ") is None
    assert main(["rank", "--index", str(artefacts.index), "--archive", str(artefacts.archive), "--out",
                 str(tmp_path / "r.PARQUET")]) == 0
    assert pq.read_table(tmp_path / "r.PARQUET").column_names[0] == "trajectory_id"


TGKILL = {"x86_64": 234, "aarch64": 131}  # syscall numbers of tgkill: a signal to one thread of a process


@pytest.mark.skipif(not sys.platform.startswith("linux") or __import__("platform").machine() not in TGKILL,
                    reason="tgkill: a signal to one thread (Linux, x86_64 or aarch64)")
def test_qoq_serve_stops_on_a_sigterm_the_kernel_hands_to_another_of_its_threads(artefacts, tmp_path):
    """A process's signal may go to any of its threads; Python runs the handler in the main thread, which an
    untimed Event.wait() never left: such a SIGTERM was never seen, the server ran on (one was found idle two
    hours after its SIGTERM). The signal is sent to a thread other than the main one."""
    import ctypes
    import os
    import signal

    from server_fixtures import start_subprocess

    p, _ = start_subprocess(artefacts.index, tmp_path / "store", "--insecure", "--featurizer-process", "off")
    try:
        def takes_sigterm(tid: int) -> bool:  # (not blocked there: grpc's own threads block it)
            status = open(f"/proc/{p.pid}/task/{tid}/status").read()
            blocked = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("SigBlk:")), 16)
            return not blocked & (1 << (signal.SIGTERM - 1))

        others = [int(t) for t in os.listdir(f"/proc/{p.pid}/task") if int(t) != p.pid and takes_sigterm(int(t))]
        assert others
        libc = ctypes.CDLL(None, use_errno=True)
        import platform

        assert libc.syscall(TGKILL[platform.machine()], p.pid, others[0], signal.SIGTERM) == 0
        assert p.wait(timeout=20) == 0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


class _InterruptedInDel:
    """An object whose ``__del__`` is where the signal's handler runs: Python drops an exception raised there."""

    def __init__(self, sig: int) -> None:
        self.sig = sig

    def __del__(self) -> None:
        import os
        import time

        os.kill(os.getpid(), self.sig)
        time.sleep(0.05)  # (the handler runs here, inside __del__)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_an_interrupt_python_dropped_in_a_callback_is_raised_again(sig):
    """CI at stop 27: a SIGTERM during `qoq import` ran its handler inside a WeakValueDictionary callback, where
    Python prints "Exception ignored" and drops the exception: the import ran to its end and exited 0 (and with
    SIGTERM then ignored, a long train would have run on for hours). The interrupt is now raised again, a moment
    later, outside the callback -- Ctrl-C's too."""
    import signal
    import time

    from qoq.cli.interrupts import terminate_as_interrupt
    from qoq.indexer.errors import Terminated

    signum = getattr(signal, sig)
    before = signal.getsignal(signal.SIGTERM)
    int_before = signal.signal(signal.SIGINT, signal.default_int_handler)  # (a background job's is SIG_IGN)
    try:
        t0 = time.monotonic()
        with pytest.raises(KeyboardInterrupt) as e:
            with terminate_as_interrupt():
                _InterruptedInDel(signum)  # (dropped at once: its __del__ runs here)
                time.sleep(5)  # the command's work going on, in a call that blocks (the signal wakes it)
        assert time.monotonic() - t0 < 1
        assert isinstance(e.value, Terminated) == (sig == "SIGTERM")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # (and the handlers as they were)
        assert signal.getsignal(signal.SIGTERM) is before
    finally:
        signal.signal(signal.SIGINT, int_before)


def test_an_interrupt_dropped_as_the_work_ends_is_raised_at_its_end():
    import signal

    from qoq.cli.interrupts import terminate_as_interrupt

    with pytest.raises(KeyboardInterrupt):
        with terminate_as_interrupt():
            _InterruptedInDel(signal.SIGTERM)
    with terminate_as_interrupt():  # and a block with nothing dropped ends as it ends
        pass


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # (the thread's, passed on)
def test_a_signal_while_the_hook_runs_and_another_threads_drop(monkeypatch):
    """Reviewed: a redelivery handled inside the unraisable hook raised there and was dropped for good (SIGTERM
    then ignored: the command ran to its end); a KeyboardInterrupt a worker thread's ``__del__`` dropped (which
    Python only prints) ended the main command."""
    import signal
    import threading
    import time

    from qoq.cli import interrupts

    real_ask = interrupts._Redelivery._ask
    calls = []

    def ask_with_a_signal_inside(self):  # the signal comes while the hook runs (a busy box, a second SIGTERM)
        calls.append(1)
        if len(calls) == 1:
            signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
            time.sleep(0.02)  # (its handler runs here, in the hook)
        real_ask(self)

    monkeypatch.setattr(interrupts._Redelivery, "_ask", ask_with_a_signal_inside)
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with interrupts.terminate_as_interrupt():
            _InterruptedInDel(signal.SIGTERM)
            time.sleep(5)
    assert time.monotonic() - t0 < 1 and len(calls) >= 2
    monkeypatch.undo()

    class RaisesInDel:
        def __del__(self):
            raise KeyboardInterrupt

    with interrupts.terminate_as_interrupt():  # another thread's dropped interrupt: not this command's
        t = threading.Thread(target=RaisesInDel)
        t.start()
        t.join()
        time.sleep(0.1)


def test_a_watch_counts_a_streak_of_closed_connections_only_until_an_answer(monkeypatch, capsys):
    """Three "Socket closed" answers apart, each followed by answers (restarts behind a tunnel), added up to a
    streak: the watch stopped with a TLS hint (the review of the diff). Three in a row over 5 s are one."""
    import types

    import grpc

    import qoq.cli.connection as connection
    import qoq.cli.top as sv

    class Closed(grpc.RpcError):
        def code(self):
            return grpc.StatusCode.UNAVAILABLE

        def details(self):
            return "failed to connect to all addresses; last error: UNAVAILABLE: ipv4:127.0.0.1:1: Socket closed"

    class Done(Exception):
        pass

    for script, told in ((["closed", "ok", "ok"] * 3, False), (["ok", "closed", "closed", "closed", "ok"], True)):
        clock, looks = [0.0], iter(script)

        def pages(client, top, finished_only):
            clock[0] += 3.0  # (3 s between looks)
            what = next(looks, None)
            if what is None:
                raise Done
            if what == "closed":
                raise Closed
            return 0, 1, []
        monkeypatch.setattr(connection, "connect", lambda a, wait=None: types.SimpleNamespace(close=lambda: None))
        monkeypatch.setattr(sv, "_ranking_pages", pages)
        monkeypatch.setattr(sv, "_sleep", lambda s: None)
        monkeypatch.setattr(sv, "_now", lambda: clock[0])
        a = types.SimpleNamespace(server="127.0.0.1:1", token=None, tls_root=None, tls_cert=None, tls_key=None,
                                  server_name=None, watch=1.0, top=20, finished_only=False, out=None,
                                  by_station=False)
        with pytest.raises(Done):
            sv.cmd_top(a)
        err = capsys.readouterr().err
        assert ("every connection for 5 s was closed" in err) == told, err

