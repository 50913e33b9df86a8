"""What `qoq rank` writes beside its scores table: `--filter-key-out KEY` (the kept demos as a robomimic filter key, mask/KEY of the source hdf5) and `--plot` (a figure of the ranking)."""
from __future__ import annotations

import csv
import os

import h5py
import numpy as np
import pytest

from conftest import synthetic_trajectories
from qoq.cli.main import main
from qoq.indexer.index import ValidationIndex
from qoq.indexer.storage import read_hdf5, write_zarr
from test_formats import write_robomimic


def robomimic_demos(path, key: str) -> list[str]:
    """What robomimic's SequenceDataset reads for ``hdf5_filter_key=key``."""
    with h5py.File(path, "r") as f:
        return [elem.decode("utf-8") for elem in np.array(f[f"mask/{key}"][:])]


@pytest.fixture(scope="module")
def ranked(tmp_path_factory):
    d = tmp_path_factory.mktemp("fk")
    trajs = synthetic_trajectories(8, t=10)
    h5 = write_robomimic(d / "demo.hdf5", trajs, {"train": [t.trajectory_id for t in trajs[:6]],
                                                  "valid": [t.trajectory_id for t in trajs[6:]]})
    assert main(["train", "--archive", str(h5), "--policy", "mlp", "--out", str(d / "p.pt"), "--steps", "20",
                 "--width", "16"]) == 0
    assert main(["index", "build", "--policy", "mlp", "--checkpoint", str(d / "p.pt"), "--validation",
                 str(h5), "--filter-key", "valid", "--out", str(d / "ix"), "--proj-dim", "64"]) == 0
    return d, h5


def _rank(d, h5, *extra) -> int:
    return main(["rank", "--index", str(d / "ix"), "--archive", str(h5), *extra])


def test_the_kept_demos_become_a_filter_key_robomimic_reads(ranked, capsys):
    d, h5 = ranked
    assert _rank(d, h5, "--budget", "3", "--out", str(d / "r.csv"), "--filter-key-out", "qoq_top") == 0
    assert "mask/qoq_top (3 demos: robomimic's train.hdf5_filter_key=qoq_top)" in capsys.readouterr().out
    kept = {r["trajectory_id"] for r in csv.DictReader(open(d / "r.csv")) if r["selected"] == "1"}
    assert len(kept) == 3 and set(robomimic_demos(h5, "qoq_top")) == kept
    assert {t.trajectory_id for t in read_hdf5(h5, filter_key="qoq_top")} == kept  # (and QoQ's own reader)
    with h5py.File(h5, "r") as f:
        a = f["mask/qoq_top"].attrs
        assert a["qoq_written_by"] == "qoq rank" and a["qoq_config_hash"] == ValidationIndex.read_config_hash(d / "ix")
        assert (a["qoq_budget"], a["qoq_ranked"], a["qoq_ranked_filter_key"]) == (3, 8, "")
        assert f["mask/qoq_top"].dtype.kind == "S" and not [k for k in f["mask"] if "tmp" in k]
        assert robomimic_demos(h5, "train") == [f"demo_{i}" for i in range(6)]  # the dataset's splits untouched
    # a key QoQ wrote is replaced; ranking within a split keeps demos of that split only
    assert _rank(d, h5, "--budget", "2", "--filter-key", "train", "--filter-key-out", "qoq_top") == 0
    got = robomimic_demos(h5, "qoq_top")
    assert len(got) == 2 and set(got) <= {f"demo_{i}" for i in range(6)}
    with h5py.File(h5, "r") as f:
        assert (f["mask/qoq_top"].attrs["qoq_ranked"], f["mask/qoq_top"].attrs["qoq_ranked_filter_key"]) == (6, "train")


@pytest.mark.parametrize("argv, message", [
    (["--filter-key-out", "train"], "mask/train exists and QoQ did not write it"),
    (["--filter-key", "valid", "--filter-key-out", "valid"], "is the split being ranked"),
    (["--filter-key-out", "a/b"], "a filter key is a name"),
    (["--filter-key-out", ""], "a filter key is a name"),
    (["--filter-key-out", "k", "--budget", "0"], "would list no demo"),
])
def test_what_would_harm_the_dataset_is_refused_before_any_work(ranked, capsys, argv, message):
    d, h5 = ranked
    before = os.stat(h5).st_mtime_ns, robomimic_demos(h5, "train"), robomimic_demos(h5, "valid")
    assert _rank(d, h5, "--out", str(d / "refused.csv"), *argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (d / "refused.csv").exists()  # (refused before the ranking: nothing written)
    assert (os.stat(h5).st_mtime_ns, robomimic_demos(h5, "train"), robomimic_demos(h5, "valid")) == before


def test_only_robomimic_archives_take_a_filter_key(ranked, capsys, tmp_path):
    d, _ = ranked
    write_zarr(tmp_path / "a.zarr", synthetic_trajectories(2, t=10))
    assert _rank(d, tmp_path / "a.zarr", "--filter-key-out", "qoq_top") == 2
    assert "writes a robomimic filter key" in capsys.readouterr().err


def test_a_filter_key_out_alone_is_enough_to_rank(ranked, capsys):
    d, h5 = ranked
    assert _rank(d, h5, "--filter-key-out", "qoq_half") == 0  # (no --out: "nothing to write" before)
    assert len(robomimic_demos(h5, "qoq_half")) == 4  # unlabelled demos: the default budget keeps half


def test_a_file_another_program_holds_open_or_a_mask_dataset_is_refused_before_any_work(ranked, capsys, tmp_path):
    import shutil
    import subprocess
    import sys

    d, h5 = ranked
    held = shutil.copy(h5, tmp_path / "held.hdf5")
    reader = subprocess.Popen([sys.executable, "-c", "import h5py, sys; f = h5py.File(sys.argv[1], 'r'); "
                               "print('open', flush=True); sys.stdin.read()", str(held)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "open"  # (a training run reading it, say)
        assert _rank(d, held, "--out", str(tmp_path / "held.csv"), "--filter-key-out", "qoq_top") == 2
        err = capsys.readouterr().err
        assert "another program has it open" in err and "HDF5_USE_FILE_LOCKING" not in err
        assert not (tmp_path / "held.csv").exists()  # (refused before the ranking)
    finally:
        reader.stdin.close()
        reader.wait(10)
    flat = shutil.copy(h5, tmp_path / "flat.hdf5")
    with h5py.File(flat, "a") as f:
        del f["mask"]
        f["mask"] = np.arange(3)
    assert _rank(d, flat, "--out", str(tmp_path / "flat.csv"), "--filter-key-out", "qoq_top") == 2
    err = capsys.readouterr().err
    assert "'mask' is a dataset" in err and "Traceback" not in err and not (tmp_path / "flat.csv").exists()


def test_rank_draws_its_ranking(ranked, capsys, tmp_path):
    d, h5 = ranked
    assert _rank(d, h5, "--budget", "3", "--plot", str(tmp_path / "fig" / "rank.png"), "--out", str(tmp_path / "r.csv")) == 0
    png = (tmp_path / "fig" / "rank.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000 and "rank.png" in capsys.readouterr().out
    assert _rank(d, h5, "--plot", str(tmp_path / "rank.svg")) == 0  # (a plot alone is something to write)
    assert (tmp_path / "rank.svg").read_text().lstrip().startswith("<?xml")
    (tmp_path / "photo.png").write_bytes(b"\x89PNG\r\n\x1a\n a user's picture")
    assert _rank(d, h5, "--plot", str(tmp_path / "fig" / "rank.png")) == 0  # (its own figure: drawn again)
    for suffix in ("pdf", "svg"):
        assert _rank(d, h5, "--plot", str(tmp_path / f"rank.{suffix}")) == 0
        assert _rank(d, h5, "--plot", str(tmp_path / f"rank.{suffix}")) == 0
    for argv, message in ((["--plot", str(tmp_path / "rank.txt")], "must end in .png, .pdf or .svg"),
                          (["--plot", str(tmp_path / "photo.png")], "is not a figure qoq rank drew"),
                          (["--plot", str(tmp_path / "r.png"), "--out", str(tmp_path / "r.png")], "is where the scores go"),
                          (["--plot", str(d / "ix" / "p.png")], "an input of this command")):
        assert _rank(d, h5, *argv) == 2 and message in capsys.readouterr().err
    assert (tmp_path / "photo.png").read_bytes().endswith(b"a user's picture")


@pytest.mark.parametrize("n, labelled, odd", [(1, False, False), (2, True, False), (7, False, False), (9, True, True)])
def test_the_rank_plot_takes_small_unlabelled_and_odd_rankings(tmp_path, n, labelled, odd):
    from qoq.cli.rank_plot import rank_plot
    from qoq.indexer.engine import Engine

    trajs = synthetic_trajectories(n, t=5)
    if not labelled:
        trajs = [type(t)(t.trajectory_id, t.obs, t.action) for t in trajs]
    scores = np.random.default_rng(n).uniform(0.2, 0.9, size=5 * n)
    if odd:  # ids matplotlib would read as TeX (savefig raised), numpy labels, a NaN and an infinite score
        trajs = [type(t)(f"demo_$\\frac${i}" + "x" * 40 * (i == 0), t.obs, t.action, np.bool_(t.success))
                 for i, t in enumerate(trajs)]
        scores[:5], scores[5:10] = np.nan, np.inf
    ranking = Engine.ranking(trajs, scores, max(1, n // 2))
    out = rank_plot(tmp_path / f"r{n}.png", ranking, scores, [5] * n, [t.trajectory_id for t in trajs],
                    {t.trajectory_id: t.success for t in trajs})
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_an_empty_selection_writes_no_filter_key(ranked):
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.formats.filter_keys import write_filter_key

    _, h5 = ranked
    with pytest.raises(InvalidInput, match="kept no demo"):
        write_filter_key(h5, "qoq_none", [])
    with h5py.File(h5, "r") as f:
        assert "mask/qoq_none" not in f


_LIMITED = ("import resource, runpy, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), resource.RLIM_INFINITY)); "
            "sys.argv = ['qoq'] + sys.argv[2:]; runpy.run_module('qoq.cli', run_name='__main__')")


def test_a_filter_key_write_with_no_room_is_refused_and_one_that_fails_keeps_the_old_key(ranked, tmp_path):
    """A full disk while HDF5 wrote the new list: h5py's RuntimeError escaped as a traceback (exit 1), or the
    library aborted (134) / crashed (139), after the old mask/KEY had been unlinked -- it was left unreadable
    (the write-failure hunt). Writes fail for real here: a file-size limit just above the file's size, which
    qoq rank now sees before it writes; past that check (the write itself called), a failure leaves the old key."""
    import hashlib
    import shutil
    import subprocess
    import sys

    d, src = ranked
    h5 = tmp_path / "w.hdf5"
    shutil.copy(src, h5)
    assert _rank(d, h5, "--budget", "3", "--filter-key-out", "qoq_keep") == 0
    old = robomimic_demos(h5, "qoq_keep")
    with h5py.File(h5, "r") as f:
        base_demos, base_masks = list(f["data"]), sorted(f["mask"])
    size, digest = os.path.getsize(h5), hashlib.sha256(h5.read_bytes()).hexdigest()
    r = subprocess.run([sys.executable, "-c", _LIMITED, str(size + 4096), "rank", "--index", str(d / "ix"),
                        "--archive", str(h5), "--budget", "6", "--filter-key-out", "qoq_keep"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "no room to write a filter key" in r.stderr, r.stderr[-2000:]
    assert hashlib.sha256(h5.read_bytes()).hexdigest() == digest  # (refused before the ranking: untouched)
    names, base = sorted(f"demo_{i}" for i in range(6)), tmp_path / "base.hdf5"
    shutil.copy(h5, base)
    for extra in (0, 512):  # (each a write HDF5 cannot finish: it needs ~4 KB more)
        shutil.copy(base, h5)
        write = (f"import resource, signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
                 f"resource.setrlimit(resource.RLIMIT_FSIZE, ({size + extra}, resource.RLIM_INFINITY)); "
                 f"from qoq.indexer.formats.filter_keys import _write_in_child; "
                 f"_write_in_child(__import__('pathlib').Path({str(h5)!r}), 'qoq_keep', {names!r}, {{'qoq_written_by': 'qoq rank'}})")
        r = subprocess.run([sys.executable, "-c", write], capture_output=True, text=True, timeout=120)
        assert r.returncode != 0 and "the filter key could not be written" in r.stderr, r.stderr[-2000:]
        assert f"mask/qoq_keep is as it was ({len(old)} demos)" in r.stderr  # (HDF5 crashed or failed: said)
        assert robomimic_demos(h5, "qoq_keep") == old
        assert _rank(d, h5, "--budget", "6", "--filter-key-out", "qoq_keep") == 0  # room again: replaced
        assert len(robomimic_demos(h5, "qoq_keep")) == 6
        with h5py.File(h5, "r") as f:  # (a broken temporary link may stay at the root, out of robomimic's way)
            assert sorted(f["mask"]) == base_masks and sorted(f["data"]) == sorted(base_demos)


def test_an_output_that_fails_to_write_is_named_with_those_written_before_it(ranked, tmp_path, monkeypatch, capsys):
    """`--out r.csv --plot p.png` with the plot's write failing (a full disk) said only "[Errno 28] No space
    left on device": not which file, nor that the table had been replaced (the write-failure hunt)."""
    import errno

    import qoq.cli.rank_plot as rank_plot_mod

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    d, h5 = ranked
    monkeypatch.setattr(rank_plot_mod, "rank_plot", full)
    assert _rank(d, h5, "--out", str(tmp_path / "r.csv"), "--plot", str(tmp_path / "p.png")) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and f"(while writing {tmp_path / 'p.png'})" in err
    assert f"(written before this failed: {tmp_path / 'r.csv'})" in err
