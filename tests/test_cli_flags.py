"""Flags that were taken and ignored, or repeated and dropped, and help that named no default (found by an
adopter's review of README and --help): each now does what it says or is refused before any work."""
from __future__ import annotations

import argparse
import csv

import pytest

from conftest import synthetic_trajectories
from qoq.cli.main import build_parser, main
from qoq.indexer.storage import write_zarr


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("flags")
    write_zarr(d / "train.zarr", synthetic_trajectories(6, seed=1))
    write_zarr(d / "val.zarr", synthetic_trajectories(2, good=True, seed=2, prefix="val"))
    assert main(["train", "--archive", str(d / "train.zarr"), "--policy", "mlp", "--out", str(d / "p.pt"),
                 "--steps", "5", "--width", "16"]) == 0
    return d


def _build(d, out, *extra):
    return main(["index", "build", "--policy", "mlp", "--checkpoint", str(d / "p.pt"), "--validation",
                 str(d / "val.zarr"), "--out", str(d / out), "--proj-dim", "none", *extra])


def test_repeated_layers_flags_add_up(trained, capsys):
    """`--layers 'trunk.*' --layers 'head.*'` kept head.* alone (the trunk's gradients dropped, rc 0)."""
    from qoq.indexer.index import ValidationIndex

    assert _build(trained, "ix2", "--layers", "trunk.*", "--layers", "head.*") == 0
    assert _build(trained, "ix1", "--layers", "trunk.*", "head.*") == 0
    m2, m1 = (ValidationIndex.read_meta(trained / x) for x in ("ix2", "ix1"))
    assert m2["featurizer"]["layers"] == ["trunk.*", "head.*"] and m2["n_params"] == m1["n_params"]
    ns = build_parser().parse_args(["eval", "diagnose", "--results", "r", "--retrain", "mlp", "--retrain", "flow",
                                    "--retrain-seeds", "0", "--retrain-seeds", "1"])
    assert ns.retrain == ["mlp", "flow"] and ns.retrain_seeds == [0, 1]
    assert build_parser().parse_args(["eval", "diagnose", "--results", "r"]).retrain == []  # (the default not shared)


@pytest.mark.parametrize("extra, says", [
    (["--index-type", "flat", "--nlist", "4"], "--nlist tunes an IVF index: it needs --index-type ivf"),
    (["--nprobe", "4"], "--nprobe tunes an IVF index"),
    (["--index-type", "ivf", "--ef-search", "4"], "--ef-search tunes an HNSW index: it needs --index-type hnsw"),
    (["--hnsw-m", "4"], "--hnsw-m tunes an HNSW index")])
def test_index_tuning_flags_of_another_index_type_are_refused(trained, capsys, extra, says):
    assert _build(trained, "ixt", *extra) == 2
    assert says in capsys.readouterr().err and not (trained / "ixt").exists()


def test_index_tuning_flags_reach_their_index(trained):
    from qoq.indexer.index import ValidationIndex

    assert _build(trained, "ixh", "--index-type", "hnsw", "--hnsw-m", "8", "--ef-search", "16") == 0
    cfg = ValidationIndex.load(trained / "ixh").index_config
    assert (cfg.kind, cfg.hnsw_m, cfg.ef_search, cfg.nlist) == ("hnsw", 8, 16, 1024)


def test_a_budget_above_the_archive_is_refused(trained, capsys):
    """It kept all 6 ("ranked 6, kept 6"): with --filter-key-out, a curated split holding the whole split."""
    assert _build(trained, "ixb") == 0
    capsys.readouterr()
    rank = ["rank", "--index", str(trained / "ixb"), "--archive", str(trained / "train.zarr"), "--out"]
    assert main(rank + [str(trained / "b.csv"), "--budget", "7"]) == 2
    assert "--budget 7 is more than the 6 trajectories" in capsys.readouterr().err
    assert not (trained / "b.csv").exists()
    assert main(rank + [str(trained / "b.csv"), "--budget", "6"]) == 0
    assert [r["selected"] for r in csv.DictReader(open(trained / "b.csv"))] == ["1"] * 6


@pytest.mark.parametrize("extra, says", [
    (["--featurizer-process", "off", "--featurizer-threads", "4"], "there is no child with --featurizer-process off"),
    (["--rate-burst", "10"], "--rate-burst sizes the --rate-limit token bucket: it needs --rate-limit")])
def test_serve_flags_that_would_be_ignored_are_refused_before_the_store_is_made(tmp_path, capsys, extra, says):
    assert main(["serve", "--index", str(tmp_path / "ix"), "--store", str(tmp_path / "s"), "--insecure",
                 *extra]) == 2
    assert says in capsys.readouterr().err and not (tmp_path / "s").exists()


IN_WORDS = ("--index-type", "--rate-burst")  # "exact flat (default)", "(default max(64, rate))"


def test_every_option_has_help_and_a_default_it_does_not_state_is_shown():
    """Each default is shown as its value (`eval paper --width`'s text named qoq train's 256, hiding its own 128)."""
    missing, unstated = [], []

    def walk(p: argparse.ArgumentParser, name: str) -> None:
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for n, sp in a.choices.items():
                    walk(sp, f"{name} {n}")
            elif a.option_strings and a.dest != "help":
                text = p.formatter_class(name)._expand_help(a) if a.help else ""
                if not text:
                    missing.append(f"{name} {a.option_strings[0]}")
                elif isinstance(a.default, (int, float, str)) and not isinstance(a.default, bool) \
                        and a.option_strings[0] not in IN_WORDS:
                    shown = f"{a.default:g}" if isinstance(a.default, float) else str(a.default)
                    if "default" not in text or shown not in text.split("default", 1)[1][:40]:
                        unstated.append(f"{name} {a.option_strings[0]} ({a.default!r}: {text!r})")

    walk(build_parser(), "qoq")
    assert not missing and not unstated, (missing, unstated)
    assert "(default: 2000)" in build_parser()._subparsers._group_actions[0].choices["train"].format_help()


def test_demo_takes_proj_dim_none_as_index_build_does():
    assert build_parser().parse_args(["demo", "--proj-dim", "none"]).proj_dim is None


def test_a_folder_given_as_an_hdf5_file_and_an_empty_store_streamed_say_so_in_one_line(trained, tmp_path, capsys):
    import numpy as np
    import zarr

    assert main(["import", str(trained / "train.zarr"), str(tmp_path / "d.zarr"), "--format", "robomimic"]) == 2
    err = capsys.readouterr().err
    assert "train.zarr is a folder, not an hdf5 file" in err and len(err.strip().splitlines()) == 1, err
    from qoq.client.archive import ArchiveError, read_demos

    g = zarr.open_group(str(tmp_path / "empty.zarr"), mode="w")
    g.create_array("data/obs", data=np.zeros((0, 4), np.float32))
    g.create_array("data/action", data=np.zeros((0, 2), np.float32))
    g.create_array("meta/episode_ends", data=np.zeros((0,), np.int64))
    with pytest.raises(ArchiveError, match="meta/episode_ends is empty: the archive holds no episodes"):
        read_demos(tmp_path / "empty.zarr")


def test_featurizer_threads_on_a_one_cpu_machine_where_auto_starts_no_child_are_refused(tmp_path, capsys,
                                                                                        monkeypatch):
    import os

    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert main(["serve", "--index", str(tmp_path / "ix"), "--store", str(tmp_path / "s"), "--insecure",
                 "--featurizer-threads", "2"]) == 2
    assert "no child with this 1-CPU machine, where --featurizer-process auto starts none" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_progress_bars_write_a_line_at_most_every_30_s_into_a_log(trained, tmp_path):
    """Off a terminal each redraw of a bar is a line: a 9-minute `qoq eval paper` wrote 170 KB of them into its
    log (the eval walkthrough). A user's own TQDM_MININTERVAL is kept. (In a process of its own, stderr a pipe:
    tqdm reads the setting when first imported.)"""
    import os
    import subprocess
    import sys

    def draws(**env: str) -> int:
        base = {k: v for k, v in os.environ.items() if k != "TQDM_MININTERVAL"}
        r = subprocess.run([sys.executable, "-m", "qoq.cli", "train", "--archive", str(trained / "train.zarr"),
                            "--policy", "mlp", "--out", str(tmp_path / "q.pt"), "--steps", "1500", "--width", "8"],
                           capture_output=True, text=True, timeout=300, env={**base, **env})
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stderr.count("train mlp")

    assert 1 <= draws() <= 3  # (a bar of 1,500 training steps, drawn at its start and end)
    assert draws(TQDM_MININTERVAL="0") > 10  # (the user's setting: every redraw)
