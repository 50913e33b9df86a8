import csv

import pytest

from conftest import LINEAR_POLICY, synthetic_trajectories
from qoq.cli.main import main
from qoq.indexer.storage import write_zarr


@pytest.fixture
def archives(tmp_path):
    write_zarr(tmp_path / "train.zarr", synthetic_trajectories(8, seed=1))
    write_zarr(tmp_path / "val.zarr", synthetic_trajectories(2, good=True, seed=2, prefix="val"))
    write_zarr(tmp_path / "neg.zarr", synthetic_trajectories(2, good=False, seed=3, prefix="fail"))
    return tmp_path


def test_train_index_rank(archives, capsys):
    d = archives
    assert main(["train", "--archive", str(d / "train.zarr"), "--policy", "mlp", "--out", str(d / "p.pt"),
                 "--steps", "40", "--width", "32"]) == 0
    assert "loss" in capsys.readouterr().out
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", str(d / "p.pt"), "--validation",
                 str(d / "val.zarr"), "--negative", str(d / "neg.zarr"), "--out", str(d / "ix"),
                 "--proj-dim", "512", "--layers", "trunk.*", "head.*"]) == 0
    assert "48 positive / 48 negative" in capsys.readouterr().out
    assert main(["rank", "--index", str(d / "ix"), "--archive", str(d / "train.zarr"), "--out", str(d / "r.csv"),
                 "--budget", "3"]) == 0
    rows = list(csv.DictReader(open(d / "r.csv")))
    assert list(rows[0]) == ["trajectory_id", "score", "rank", "n_pairs", "selected"]
    assert sorted(r["trajectory_id"] for r in rows) == sorted(f"demo_{i}" for i in range(8))
    assert [int(r["rank"]) for r in rows] == list(range(1, 9))
    assert [r["selected"] for r in rows] == ["1"] * 3 + ["0"] * 5
    scores = [float(r["score"]) for r in rows]
    assert scores == sorted(scores, reverse=True)

    # a different checkpoint at the recorded path no longer matches the index
    assert main(["train", "--archive", str(d / "train.zarr"), "--policy", "mlp", "--out", str(d / "p.pt"),
                 "--steps", "5", "--width", "32", "--seed", "9"]) == 0
    capsys.readouterr()
    assert main(["rank", "--index", str(d / "ix"), "--archive", str(d / "train.zarr"), "--out", str(d / "r2.csv")]) == 2
    assert "does not match the index" in capsys.readouterr().err
    assert not (d / "r2.csv").exists()


def test_an_index_refuses_a_torch_that_draws_another_projection_from_its_seed(archives, monkeypatch, capsys):
    """The config hash names the OPORP projection by its seed; torch.randperm is what turns the seed into a
    permutation, and no torch release promises the same one: new vectors would then silently not compare
    with the index's. The index records the projection's own digest (and torch's version)."""
    import torch

    from qoq.indexer.index import ValidationIndex

    d = archives
    assert main(["train", "--archive", str(d / "train.zarr"), "--policy", "mlp", "--out", str(d / "p.pt"),
                 "--steps", "5", "--width", "16"]) == 0
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", str(d / "p.pt"), "--validation",
                 str(d / "val.zarr"), "--out", str(d / "ix"), "--proj-dim", "64"]) == 0
    meta = ValidationIndex.read_meta(d / "ix")
    assert len(meta["projection_digest"]) == 16 and meta["torch"] == torch.__version__
    assert main(["rank", "--index", str(d / "ix"), "--archive", str(d / "train.zarr"), "--out", str(d / "r.csv")]) == 0
    capsys.readouterr()
    real = torch.randperm
    monkeypatch.setattr(torch, "randperm", lambda n, generator=None: real(n, generator=generator).flip(0))
    assert main(["rank", "--index", str(d / "ix"), "--archive", str(d / "train.zarr"), "--out", str(d / "r2.csv")]) == 2
    err = capsys.readouterr().err
    assert "differs from the one the index was built with, under the same torch" in err and "rebuild the index" in err
    import json

    m = json.loads((d / "ix" / "index.json").read_text())
    m["meta"]["torch"] = "1.0.0"  # (as an index another torch built records)
    (d / "ix" / "index.json").write_text(json.dumps(m))
    assert main(["rank", "--index", str(d / "ix"), "--archive", str(d / "train.zarr"), "--out", str(d / "r2.csv")]) == 2
    err = capsys.readouterr().err
    assert "draws another OPORP projection from seed 0 than the torch 1.0.0" in err and "use torch 1.0.0" in err, err
    assert not (d / "r2.csv").exists()


def test_user_policy_factory(archives, tmp_path, monkeypatch, capsys):
    mod = tmp_path / "my_policies.py"
    mod.write_text(LINEAR_POLICY)
    (tmp_path / "ck.bin").write_bytes(b"weights")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert main(["index", "build", "--policy", "my_policies:make", "--checkpoint", str(tmp_path / "ck.bin"),
                 "--validation", str(archives / "val.zarr"), "--out", str(tmp_path / "ix"), "--proj-dim", "none"]) == 0
    assert "dim 12" in capsys.readouterr().out
    assert main(["rank", "--index", str(tmp_path / "ix"), "--archive", str(archives / "train.zarr"),
                 "--out", str(tmp_path / "r.csv")]) == 0
    # it has no obs_dim/action_dim: the validation set's are recorded and archives are checked against them
    # (an archive of another action dim was scored without complaint: found by a custom-policy review)
    from qoq.indexer.index import ValidationIndex

    meta = ValidationIndex.read_meta(tmp_path / "ix")
    assert (meta["obs_dim"], meta["action_dim"]) == (5, 2)
    write_zarr(tmp_path / "act1.zarr", synthetic_trajectories(2, act_dim=1))
    capsys.readouterr()
    assert main(["rank", "--index", str(tmp_path / "ix"), "--archive", str(tmp_path / "act1.zarr"),
                 "--out", str(tmp_path / "r1.csv")]) == 2
    err = capsys.readouterr().err
    assert "action dim 1, expected 2" in err and "scoring" not in err  # (refused before a progress bar is drawn)
    assert f"{tmp_path / 'act1.zarr'}: trajectory" in err  # (which archive: a negative set may hold a demo_0 too)
    # a checkpoint folder (config + weights, as LeRobot saves one) is hashed file by file
    (tmp_path / "ckdir").mkdir()
    (tmp_path / "ckdir" / "config.json").write_text("{}")
    (tmp_path / "ckdir" / "weights.pt").write_bytes(b"w")
    assert main(["index", "build", "--policy", "my_policies:make", "--checkpoint", str(tmp_path / "ckdir"),
                 "--validation", str(archives / "val.zarr"), "--out", str(tmp_path / "ixd"), "--proj-dim", "none"]) == 0
    assert main(["rank", "--index", str(tmp_path / "ixd"), "--archive", str(archives / "train.zarr"),
                 "--out", str(tmp_path / "rd.csv")]) == 0
    # outputs may not go into it (the index recorded it; no --checkpoint given): a file written there changed
    # its digest, and the index no longer loaded; nor may a pair store, nor one inside the index
    from qoq.indexer.errors import InvalidInput
    from qoq.server.app import ServerConfig, open_scorer

    rank_d = ["rank", "--index", str(tmp_path / "ixd"), "--archive", str(archives / "train.zarr")]
    capsys.readouterr()
    for argv in (rank_d + ["--out", str(tmp_path / "ckdir" / "r.csv")],
                 rank_d + ["--out", str(tmp_path / "rd3.csv"), "--plot", str(tmp_path / "ckdir" / "p.png")]):
        assert main(argv) == 2 and "an input of this command" in capsys.readouterr().err
    for store, what in ((tmp_path / "ckdir" / "store", "the policy checkpoint folder"), (tmp_path / "ixd" / "s", "the index")):
        with pytest.raises(InvalidInput, match=f"--store {store} is inside {what}"):
            open_scorer(tmp_path / "ixd", store, ServerConfig(insecure=True, featurizer_process=False))
    assert sorted(p.name for p in (tmp_path / "ckdir").iterdir()) == ["config.json", "weights.pt"]
    assert main(rank_d + ["--out", str(tmp_path / "rd4.csv")]) == 0
    # a folder that changed says what changed in it (it said "built with another checkpoint")
    (tmp_path / "ckdir" / "notes.txt").write_text("x")
    capsys.readouterr()
    assert main(rank_d + ["--out", str(tmp_path / "rd2.csv")]) == 2
    assert "files of the folder were added notes.txt -- its digest covers every file" in capsys.readouterr().err
    (tmp_path / "ckdir" / "notes.txt").unlink()
    (tmp_path / "ckdir" / "weights.pt").write_bytes(b"other weights")
    assert main(["rank", "--index", str(tmp_path / "ixd"), "--archive", str(archives / "train.zarr"),
                 "--out", str(tmp_path / "rd2.csv")]) == 2  # the folder's contents changed
    assert "were changed weights.pt" in capsys.readouterr().err
    assert main(["index", "build", "--policy", "my_policies:missing", "--checkpoint", str(tmp_path / "ck.bin"),
                 "--validation", str(archives / "val.zarr"), "--out", str(tmp_path / "ix2")]) == 2
    assert "cannot load policy factory" in capsys.readouterr().err


def test_bad_inputs_give_one_clear_error(archives, capsys):
    d = archives
    assert main(["train", "--archive", str(d / "nope.zarr"), "--policy", "mlp", "--out", str(d / "p.pt")]) == 2
    assert "no such" in capsys.readouterr().err
    (d / "bad.pt").write_bytes(b"garbage")
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", str(d / "bad.pt"), "--validation",
                 str(d / "val.zarr"), "--out", str(d / "ix")]) == 2
    assert "not a readable QoQ checkpoint" in capsys.readouterr().err
    assert not (d / "ix").exists()
    with pytest.raises(SystemExit):
        main(["index", "build", "--policy", "mlp", "--checkpoint", "x", "--validation", "y", "--out", "z",
              "--proj-dim", "zero"])


def test_serve_says_so_before_it_reads_a_big_store(tmp_path, capsys):
    """It said nothing until 'listening on' while a store's vectors were read into memory (a review)."""
    import json

    from qoq.cli.serving import _say_what_opens

    (tmp_path / "state.json").write_text(json.dumps({"n_pairs": 200_000, "dim": 2048}))
    _say_what_opens(str(tmp_path))
    assert "200,000 stored pairs (1.5 GB of vectors to read into memory)" in capsys.readouterr().err
    _say_what_opens(str(tmp_path), into_memory=False)  # (--vectors disk: read and checked, left there)
    assert "(1.5 GB of vectors to read and check; --vectors disk leaves them there)" in capsys.readouterr().err
    (tmp_path / "state.json").write_text(json.dumps({"n_pairs": 100, "dim": 2048}))  # small: nothing to say
    _say_what_opens(str(tmp_path))
    (tmp_path / "state.json").write_text("[1, 2")  # (damaged: the store's own open says so)
    _say_what_opens(str(tmp_path / "none"))
    _say_what_opens(str(tmp_path))
    assert capsys.readouterr().err == ""
