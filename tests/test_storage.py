import h5py
import numpy as np
import pytest

from conftest import synthetic_trajectories
from qoq.indexer.errors import CorruptArtefact, InvalidInput
from qoq.indexer.storage import read_archive, read_hdf5, read_zarr, write_hdf5, write_zarr
from qoq.indexer.trajectory import Trajectory


def test_zarr_roundtrip(tmp_path):
    trajs = synthetic_trajectories(5)
    trajs[3].success = None
    write_zarr(tmp_path / "s.zarr", trajs)
    back = read_archive(tmp_path / "s.zarr")
    assert [t.trajectory_id for t in back] == [t.trajectory_id for t in trajs]
    assert [t.success for t in back] == [t.success for t in trajs]
    for a, b in zip(trajs, back):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.action, b.action)


def test_reads_a_plain_replay_buffer_without_qoq_meta(tmp_path):
    import zarr

    root = zarr.open_group(str(tmp_path / "rb.zarr"), mode="w", zarr_format=2)
    root.create_array("data/obs", data=np.ones((7, 3), np.float32))
    root.create_array("data/action", data=np.zeros((7, 2), np.float32))
    root.create_array("meta/episode_ends", data=np.array([3, 7]))
    back = read_zarr(tmp_path / "rb.zarr")
    assert [(t.trajectory_id, len(t), t.success) for t in back] == [("episode_0", 3, None), ("episode_1", 4, None)]


def test_robomimic_hdf5_with_obs_keys_and_mask(tmp_path):
    p = tmp_path / "demo.hdf5"
    with h5py.File(p, "w") as f:
        for i, n in enumerate([4, 6]):
            g = f.create_group(f"data/demo_{i}")
            g["obs/object"] = np.full((n, 3), i, np.float32)
            g["obs/robot0_eef_pos"] = np.full((n, 2), 10 + i, np.float32)
            g["obs/agentview_image"] = np.zeros((n, 4, 4, 3), np.uint8)
            g["actions"] = np.zeros((n, 7), np.float32)
        f["mask/valid"] = np.array([b"demo_1"])
    trajs = read_hdf5(p, ["robot0_eef_pos", "object"])
    assert [t.trajectory_id for t in trajs] == ["demo_0", "demo_1"]
    assert trajs[1].obs.shape == (6, 5) and trajs[1].obs[0, 0] == 11 and trajs[1].obs[0, 2] == 1
    assert [t.trajectory_id for t in read_hdf5(p, ["object"], filter_key="valid")] == ["demo_1"]
    with pytest.raises(InvalidInput, match="lacks keys"):
        read_hdf5(p, ["nope"])
    out = write_hdf5(tmp_path / "w.hdf5", synthetic_trajectories(2))
    assert [len(t) for t in read_archive(out)] == [24, 24]


def test_robomimic_keys_of_other_widths_per_demo_and_empty_demos_are_refused(tmp_path):
    """A demo whose keys had other widths with the same total (eef_pos 2 + gripper 2 where the others have
    3 + 1) was read with its columns misaligned, without a word; an empty demo said 'cannot reshape'."""
    p = tmp_path / "demo.hdf5"
    with h5py.File(p, "w") as f:
        for i, (a, b) in enumerate([(3, 1), (3, 1), (2, 2)]):
            f[f"data/demo_{i}/obs/robot0_eef_pos"] = np.zeros((5, a), np.float32)
            f[f"data/demo_{i}/obs/robot0_gripper_qpos"] = np.zeros((5, b), np.float32)
            f[f"data/demo_{i}/actions"] = np.zeros((5, 7), np.float32)
        f["data/demo_3/obs/robot0_eef_pos"] = np.zeros((0, 3), np.float32)
        f["data/demo_3/obs/robot0_gripper_qpos"] = np.zeros((0, 1), np.float32)
        f["data/demo_3/actions"] = np.zeros((0, 7), np.float32)
        f["mask/first"] = np.array([b"demo_0", b"demo_1"])
        f["mask/empty"] = np.array([b"demo_0", b"demo_3"])
    with pytest.raises(InvalidInput, match="demo_2/obs/robot0_eef_pos has 2 values per step, data/demo_0/obs/robot0_eef_pos 3"):
        read_archive(p)
    from qoq.client.archive import ArchiveError, read_demos

    with pytest.raises(ArchiveError, match="demo_2/obs/robot0_eef_pos has 2 values per step"):  # qoq stream's reader
        read_demos(p)  # (it streamed the demo misaligned: found by a review)
    assert len(read_archive(p, filter_key="first")) == 2
    with pytest.raises(InvalidInput, match="data/demo_3 is empty"):
        read_archive(p, filter_key="empty")


@pytest.mark.parametrize("bad,msg", [
    (Trajectory("x", np.zeros((0, 3)), np.zeros((0, 2))), "empty"),
    (Trajectory("x", np.full((3, 3), np.nan), np.zeros((3, 2))), "NaN/Inf at step 0"),
    (Trajectory("x", np.zeros((3, 3)), np.zeros((4, 2))), "3 observations but 4 actions"),
    (Trajectory("", np.zeros((3, 3)), np.zeros((3, 2))), "non-empty string"),
])
def test_bad_trajectories_are_refused_and_nothing_is_written(tmp_path, bad, msg):
    with pytest.raises(InvalidInput, match=msg):
        write_zarr(tmp_path / "s.zarr", synthetic_trajectories(2, obs_dim=3) + [bad])
    assert list(tmp_path.iterdir()) == []  # no half-written store, no temp dir left


def test_mixed_dims_duplicates_and_unknown_formats(tmp_path):
    a = synthetic_trajectories(1, obs_dim=3)
    b = synthetic_trajectories(1, obs_dim=4, prefix="other")
    with pytest.raises(InvalidInput, match="disagree"):
        write_zarr(tmp_path / "s.zarr", a + b)
    with pytest.raises(InvalidInput, match="duplicate"):
        write_zarr(tmp_path / "s.zarr", a + a)
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(InvalidInput, match="unknown archive format"):
        read_archive(tmp_path / "x.txt")
    with pytest.raises(InvalidInput, match="no such"):
        read_archive(tmp_path / "missing.zarr")
    (tmp_path / "broken.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(CorruptArtefact):
        read_archive(tmp_path / "broken.hdf5")
    (tmp_path / "empty.zarr").mkdir()
    with pytest.raises((InvalidInput, CorruptArtefact)):
        read_archive(tmp_path / "empty.zarr")


def test_json_artefacts_are_strict_json_with_undefined_metrics_as_null(tmp_path):
    import json

    from qoq.indexer.files import write_json_atomic

    p = tmp_path / "summary.json"
    write_json_atomic(p, {"rate": float("nan"), "rows": [1.5, float("inf"), (np.float64("-inf"), 2)], "n": 3})

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    assert json.loads(p.read_text(), parse_constant=refuse) == {"rate": None, "rows": [1.5, None, [None, 2]], "n": 3}


def test_two_writers_of_one_path_each_rename_a_whole_file(tmp_path):
    """Two atomic writes of one path at once (two ``qoq top --watch --out`` of one file): with one shared
    temp name the second truncated the first's half-written file and renamed it; the first's rename then
    failed on its vanished file."""
    from qoq.indexer.files import atomic_path

    p = tmp_path / "ranking.csv"
    with atomic_path(p) as first:
        first.write_text("first, half")
        with atomic_path(p) as second:
            assert second != first
            second.write_text("second, whole\n")
        assert p.read_text() == "second, whole\n"
        with open(first, "a") as f:
            f.write(", now whole\n")
    assert p.read_text() == "first, half, now whole\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["ranking.csv"]
    with pytest.raises(OSError), atomic_path(p) as failed:
        failed.write_text("x")
        raise OSError("disk full")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["ranking.csv"]


def test_a_write_sweeps_the_temp_files_killed_writers_of_its_path_left(tmp_path):
    """Each kill mid-write left a temp file of its own for good (a state.json rewritten at every commit, a
    watched --out): the next write of the path removes those whose writer is gone and that are over a minute
    old, and nothing else."""
    import os
    import subprocess
    import time

    from qoq.indexer.files import STALE_AFTER_S, atomic_path

    gone = subprocess.Popen(["true"])
    gone.wait()
    old = time.time() - STALE_AFTER_S - 5
    p = tmp_path / "state.json"
    names = {"dead_old": f".state.json.{gone.pid}-0badc0de.tmp", "dead_fresh": f".state.json.{gone.pid}-0000beef.tmp",
             "alive_old": f".state.json.{os.getppid()}-0badc0de.tmp", "fixed_old": ".state.json.tmp",
             "other_path": f".other.json.{gone.pid}-0badc0de.tmp", "users": ".state.json.notes"}
    for key, n in names.items():
        (tmp_path / n).write_text("x")
        if key != "dead_fresh":
            os.utime(tmp_path / n, (old, old))
    with atomic_path(p) as t:
        t.write_text("{}")
    left = {x.name for x in tmp_path.iterdir()}
    assert left == {"state.json"} | {names[k] for k in ("dead_fresh", "alive_old", "other_path", "users")}


def test_a_long_file_name_still_gets_a_temp_file(tmp_path):
    """The temp name adds the writer's pid and a token: a name near the file system's limit was refused."""
    from qoq.indexer.files import atomic_path

    p = tmp_path / ("r" * 240 + ".csv")
    with atomic_path(p) as t:
        assert len(t.name.encode()) <= 255
        t.write_text("ok\n")
    assert p.read_text() == "ok\n" and len(list(tmp_path.iterdir())) == 1


@pytest.mark.parametrize("group", ["meta/episode_ends", "meta/success", "meta/trajectory_id"])
def test_a_replay_buffer_with_a_group_where_an_array_belongs_is_invalid_input(tmp_path, group):
    import zarr

    root = zarr.open_group(str(tmp_path / "rb.zarr"), mode="w", zarr_format=3)
    root.create_array("data/obs", data=np.ones((7, 3), np.float32))
    root.create_array("data/action", data=np.zeros((7, 2), np.float32))
    if group != "meta/episode_ends":
        root.create_array("meta/episode_ends", data=np.array([3, 7]))
    root.create_group(group)
    for read in (read_zarr, read_archive):
        with pytest.raises(InvalidInput, match=group.split("/")[1]):
            read(tmp_path / "rb.zarr")


def test_read_zarr_refuses_success_labels_that_do_not_fit(tmp_path):
    import zarr

    write_zarr(tmp_path / "s.zarr", synthetic_trajectories(3))
    root = zarr.open_group(str(tmp_path / "s.zarr"), mode="a")
    root.create_array("meta/success", data=np.ones(2, np.int8), overwrite=True)
    with pytest.raises(InvalidInput, match="2 success labels for 3 episodes"):
        read_zarr(tmp_path / "s.zarr")
    for bad, shown in (([1, 2, 0], "episode 1 is 2"), ([0.5, 1.0, 0.0], "episode 0 is 0.5")):  # (2 read as success)
        root.create_array("meta/success", data=np.array(bad), overwrite=True)
        with pytest.raises(InvalidInput, match=shown):
            read_zarr(tmp_path / "s.zarr")
    root.create_array("meta/success", data=np.array([True, False, True]), overwrite=True)
    assert [t.success for t in read_zarr(tmp_path / "s.zarr")] == [True, False, True]
    root.create_array("meta/success", data=np.array([-1, 0, 1], np.int8), overwrite=True)
    assert [t.success for t in read_zarr(tmp_path / "s.zarr")] == [None, False, True]
    root.create_array("meta/success", data=np.array([np.nan, -2.0, 1.0]), overwrite=True)  # (read as unknown before)
    assert [t.success for t in read_zarr(tmp_path / "s.zarr")] == [None, None, True]


@pytest.mark.parametrize("mangle, msg", [
    (lambda f: f.create_dataset("data/stray", data=np.zeros(3)), "data/stray is a dataset"),
    (lambda f: (f.__delitem__("data/demo_0/obs"), f.create_dataset("data/demo_0/obs", data=np.zeros((4, 3)))),
     "lacks the group 'obs' \\(a robomimic"),
    (lambda f: f.__delitem__("data/demo_0/actions"), "lacks the dataset 'actions' \\(a robomimic"),  # (it named both)
])
def test_a_malformed_robomimic_file_is_invalid_input(tmp_path, mangle, msg):
    write_hdf5(tmp_path / "d.hdf5", synthetic_trajectories(2))
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        mangle(f)
    with pytest.raises(InvalidInput, match=msg):
        read_archive(tmp_path / "d.hdf5")


def test_a_group_under_obs_is_read_past_unless_named(tmp_path):
    """e.g. a group of camera streams beside the low-dim keys: the default keys skip it, naming it is an error."""
    trajs = synthetic_trajectories(2)
    write_hdf5(tmp_path / "d.hdf5", trajs)
    with h5py.File(tmp_path / "d.hdf5", "a") as f:
        for d in ("demo_0", "demo_1"):
            f.create_dataset(f"data/{d}/obs/cameras/front", data=np.zeros((24, 2, 2)))
    assert [t.obs.shape for t in read_archive(tmp_path / "d.hdf5")] == [t.obs.shape for t in trajs]
    assert len(read_archive(tmp_path / "d.hdf5", ["state"])) == 2
    with pytest.raises(InvalidInput, match="obs/cameras is a group"):
        read_archive(tmp_path / "d.hdf5", ["state", "cameras"])


def test_a_store_replacement_killed_between_its_renames_leaves_the_old_store_readable(tmp_path, monkeypatch):
    """write_zarr deleted the old store, then renamed the new one in: a kill during the delete left a store
    without its zarr.json, refused as "not a zarr store" and then also refused as an output (seen 3 of ~70
    kills of qoq import). The old store now goes aside in one rename and comes back if the new one is missing."""
    import os

    from qoq.indexer.swap import aside_of as aside
    from qoq.indexer.storage import read_archive

    a, b = synthetic_trajectories(3), synthetic_trajectories(5)
    p = write_zarr(tmp_path / "s.zarr", a)
    real = os.replace

    class Killed(BaseException):
        pass

    def killed_before_the_new_store_goes_in(src, dst):  # (zarr renames its own files too: those pass)
        if os.fspath(dst) == os.fspath(p) and aside(p).exists():
            raise Killed
        return real(src, dst)

    monkeypatch.setattr(os, "replace", killed_before_the_new_store_goes_in)
    monkeypatch.setattr("qoq.indexer.formats.replay_buffer.recover_store", lambda path: False)  # (a kill: no clean-up)
    with pytest.raises(Killed):
        write_zarr(p, b)
    monkeypatch.undo()
    assert not p.exists() and aside(p).is_dir()
    assert [t.trajectory_id for t in read_archive(p)] == [t.trajectory_id for t in a]  # recovered, whole
    assert not aside(p).exists()
    write_zarr(p, b)  # and it can be replaced again
    assert len(read_zarr(p)) == 5 and not aside(p).exists()
    os.replace(p, aside(p))  # (the same state, found by the writer first)
    write_zarr(p, a)
    assert len(read_zarr(p)) == 3 and not aside(p).exists()


def _leftovers(d, name="s.zarr"):
    return sorted(p.name for p in d.iterdir() if p.name.startswith(f".{name}."))


def test_the_temp_folder_of_a_killed_writer_is_removed_by_the_next_writer_never_a_live_ones(tmp_path):
    """A writer killed (-9) after filling its temp folder left it beside the store for good. Each temp folder is
    held by an flock on its .lock sibling: the next writer removes those no process holds; a folder without a lock
    file is never touched (a user's .s.zarr.previous beside s.zarr has a temp folder's name)."""
    import os
    import subprocess
    import sys
    import time

    from qoq.indexer.swap import temp_dir

    p = write_zarr(tmp_path / "s.zarr", synthetic_trajectories(2))
    from pathlib import Path

    tests = str(Path(__file__).parent)
    kill = (f"import os, signal, sys\nimport qoq.indexer.storage as s\nsys.path.insert(0, {tests!r})\n"
            "from conftest import synthetic_trajectories\n"
            "s.swap_in = lambda tmp, path: os.kill(os.getpid(), signal.SIGKILL)\n"
            f"s.write_zarr({str(p)!r}, synthetic_trajectories(3))\n")
    r = subprocess.run([sys.executable, "-c", kill], capture_output=True, timeout=120)
    assert r.returncode == -9, r.stderr
    dead = _leftovers(tmp_path)
    assert len(dead) == 2 and dead[1] == dead[0] + ".lock" and (tmp_path / dead[0] / "zarr.json").exists()
    old = tmp_path / ".s.zarr.previous"  # unlocked (a user's; or an older QoQ's temp folder), and old
    (old / "data").mkdir(parents=True)
    (old / "data" / "chunk").write_bytes(b"x")
    for q in (old / "data" / "chunk", old / "data", old):
        os.utime(q, (time.time() - 30 * 86400,) * 2)
    (tmp_path / ".s.zarr.notes").mkdir()  # (not a temp folder's name)
    with temp_dir(p) as live:  # a live writer (its flock held by another open file: refused to a cleaner)
        (live / "zarr.json").write_text("{}")
        write_zarr(p, synthetic_trajectories(4))
        assert _leftovers(tmp_path) == sorted([live.name, live.name + ".lock", old.name, ".s.zarr.notes"])
    assert len(read_zarr(p)) == 4 and _leftovers(tmp_path) == sorted([old.name, ".s.zarr.notes"])


def test_a_temp_folder_removed_while_it_was_filled_replaces_nothing(tmp_path, monkeypatch):
    """Where flock does not exclude other processes (NFS), a cleaner may take a live writer's temp folder for a
    dead one's and remove it; zarr then fills a new one at that path, partial. It was swapped in as the store."""
    import shutil

    import qoq.indexer.storage as storage

    p = write_zarr(tmp_path / "s.zarr", synthetic_trajectories(2))
    real = storage._fill

    def cleaned_midway(tmp, trajs, attrs):
        real(tmp, trajs, attrs)
        shutil.rmtree(tmp)  # (the cleaner: remove_stale removes the folder, then its lock file)
        tmp.with_name(tmp.name + ".lock").unlink()
        real(tmp, trajs[:1], attrs)  # (the rest of the write recreates the folder)
    monkeypatch.setattr(storage, "_fill", cleaned_midway)
    with pytest.raises(OSError, match="removed this write's temporary folder while it was being filled"):
        write_zarr(p, synthetic_trajectories(3))
    assert len(read_zarr(p)) == 2 and _leftovers(tmp_path) == []


def test_a_symlinked_store_is_replaced_again_and_again(tmp_path):
    """The first write moved the symlink aside and rmtree left it there (it refuses symlinks): every later
    write failed with ENOTDIR."""
    import os

    real = write_zarr(tmp_path / "real.zarr", synthetic_trajectories(2))
    link = tmp_path / "out.zarr"
    os.symlink(real, link)
    for n in (3, 4, 5):
        write_zarr(link, synthetic_trajectories(n))
        assert len(read_zarr(link)) == n and not link.is_symlink()
    assert len(read_zarr(real)) == 2 and _leftovers(tmp_path, "out.zarr") == []


def test_a_reader_recovering_the_store_between_a_writers_renames_makes_it_retry_not_fail(tmp_path, monkeypatch):
    """A reader that found the store missing (the old one aside: it took the writer for a killed one) moved it
    back, and the writer's second rename failed with a raw "[Errno 39] Directory not empty"."""
    import os

    from qoq.indexer.formats.replay_buffer import recover_store
    from qoq.indexer.swap import aside_of

    p = write_zarr(tmp_path / "s.zarr", synthetic_trajectories(2))
    real, times = os.replace, [1]

    def reader_in_between(src, dst):
        real(src, dst)
        if os.fspath(dst) == os.fspath(aside_of(p)) and times[0]:
            times[0] -= 1
            assert recover_store(p)

    monkeypatch.setattr(os, "replace", reader_in_between)
    write_zarr(p, synthetic_trajectories(3))
    assert len(read_zarr(p)) == 3 and _leftovers(tmp_path) == []
    times[0] = 2  # (and again: a clear error; the old store in place)
    with pytest.raises(OSError, match="another process recovered it while this write was replacing it .*run it again"):
        write_zarr(p, synthetic_trajectories(5))
    assert len(read_zarr(p)) == 3 and _leftovers(tmp_path) == []


def test_a_kill_while_the_replaced_store_is_deleted_leaves_nothing_to_resurrect(tmp_path, monkeypatch):
    """The old store was deleted in place (rmtree of .s.zarr.old): a kill midway left its metadata without its
    chunks there, and once the new store was gone (removed by hand) a read moved that back as a whole store."""
    import shutil
    from pathlib import Path

    from qoq.indexer import swap
    from qoq.indexer.formats.replay_buffer import recover_store

    p = write_zarr(tmp_path / "s.zarr", synthetic_trajectories(2))
    real = shutil.rmtree

    def killed(path, *a, **kw):
        if Path(path).name.startswith(".s.zarr.old") and Path(path).exists():
            for c in sorted(Path(path).rglob("c")):  # the chunks go first, the metadata stays: the kill
                real(c)
            raise KeyboardInterrupt
        return real(path, *a, **kw)

    monkeypatch.setattr(swap.shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        write_zarr(p, synthetic_trajectories(3))
    monkeypatch.undo()
    assert len(read_zarr(p)) == 3
    real(p)  # (the user removes the new store)
    assert not recover_store(p) and not p.exists()
    write_zarr(p, synthetic_trajectories(4))  # (the next write removes the killed delete's trash)
    assert len(read_zarr(p)) == 4 and _leftovers(tmp_path) == []


def test_filling_a_store_keeps_its_temp_folder_the_one_the_writer_made(tmp_path):
    """zarr's mode "w" deleted and re-made the temp folder it was given: the folder's inode changed (when
    the file system did not hand the same number back), and the writer's check that nobody removed its
    folder failed about one write in a hundred with "another process removed this write's temporary
    folder" (found by a review: 9 of 400 iterations of two writes, and once in `qoq demo`)."""
    import os

    from qoq.indexer.storage import _fill
    from qoq.indexer.swap import temp_dir

    with temp_dir(tmp_path / "store.zarr") as tmp:
        fd = os.open(tmp, os.O_RDONLY)
        try:
            _fill(tmp, synthetic_trajectories(n=2, seed=0), None)
            assert os.fstat(fd).st_nlink > 0  # the folder made for the write is still the one at tmp
            assert os.path.samestat(os.fstat(fd), os.stat(tmp))
        finally:
            os.close(fd)


def test_robomimic_success_attributes_are_read_by_the_zarr_rules_never_by_truthiness(tmp_path):
    """bool() of the attribute took the strings "False" and "0", and -1 (unknown), NaN and 2, for
    successes: --only-successes trained on failures and qoq import wrote them as 1 (found by a review)."""
    p = tmp_path / "labels.hdf5"
    labels = [True, np.False_, "False", "0", b"true", -1, np.nan, 1, "unknown"]
    with h5py.File(p, "w") as f:
        for i, s in enumerate(labels):
            f[f"data/demo_{i}/obs/x"] = np.zeros((3, 2), np.float32)
            f[f"data/demo_{i}/actions"] = np.zeros((3, 1), np.float32)
            f[f"data/demo_{i}"].attrs["success"] = s
        f["data/demo_9/obs/x"] = np.zeros((3, 2), np.float32)
        f["data/demo_9/actions"] = np.zeros((3, 1), np.float32)
    got = {t.trajectory_id: t.success for t in read_hdf5(p)}
    assert [got[f"demo_{i}"] for i in range(10)] == [True, False, False, False, True, None, None, True, None, None]
    with h5py.File(p, "a") as f:
        f["data/demo_9"].attrs["success"] = 2
    with pytest.raises(InvalidInput, match="data/demo_9 attribute 'success': success label 2 is not"):
        read_hdf5(p)


@pytest.mark.parametrize("dtype", [np.complex64, np.dtype([("x", "<f4"), ("y", "<f4")])])
def test_observations_that_are_not_real_numbers_are_refused_in_every_reader(tmp_path, dtype):
    """Complex observations were scored with their imaginary part dropped (a numpy warning only), a
    compound dtype was a TypeError traceback from qoq rank and qoq import (found by a review)."""
    import zarr

    from qoq.client.archive import ArchiveError, read_demos

    h5, zr = tmp_path / "bad.hdf5", tmp_path / "bad.zarr"
    with h5py.File(h5, "w") as f:
        f["data/demo_0/obs/x"] = np.zeros((3, 2), dtype)
        f["data/demo_0/actions"] = np.zeros((3, 1), np.float32)
    root = zarr.open_group(str(zr), mode="w")
    root.create_array("data/obs", data=np.zeros((3, 2), np.complex64))
    root.create_array("data/action", data=np.zeros((3, 1), np.float32))
    root.create_array("meta/episode_ends", data=np.array([3], np.int64))
    for path in (h5, zr) if dtype == np.complex64 else (h5,):
        with pytest.raises(InvalidInput, match="must be real numbers"):
            read_archive(path, ["x"] if path == h5 else None)
        with pytest.raises(ArchiveError, match="must be real numbers"):
            read_demos(path, ["x"] if path == h5 else None)


def test_a_temp_folder_another_thread_still_fills_after_an_interrupt_is_cleaned_by_the_next_writer(tmp_path):
    """Ctrl-C during `qoq import`: zarr's event-loop thread went on writing chunks after the main thread's
    wait ended, the rmtree raced it and the lock file was deleted, so no later run removed the folder
    (63 MB left for good: a review). Its lock now stays while the folder does."""
    import os
    import threading
    import time

    from qoq.indexer.swap import remove_stale, temp_dir

    target = tmp_path / "store.zarr"
    stop, writing = threading.Event(), threading.Event()
    box = {}

    def writer(d):  # a thread that keeps writing into the temp folder, as zarr's loop does
        i = 0
        while not stop.is_set():
            try:
                (d / "c").mkdir(parents=True, exist_ok=True)  # (zarr makes the folders of a chunk it writes)
                (d / "c" / str(i)).write_bytes(b"x" * 64)
                writing.set()
            except OSError:
                pass
            i += 1
            time.sleep(0.001)

    with pytest.raises(KeyboardInterrupt):
        with temp_dir(target) as tmp:
            box["tmp"] = tmp
            th = threading.Thread(target=writer, args=(tmp,), daemon=True)
            th.start()
            assert writing.wait(5)
            raise KeyboardInterrupt
    time.sleep(0.2)  # (the writer goes on: it makes the folder again)
    tmp = box["tmp"]
    assert tmp.with_name(tmp.name + ".lock").exists()  # (the folder may come back: its lock stays)
    remove_stale(target)  # another writer while this process lives: the lock is held, the writing thread's
    assert tmp.with_name(tmp.name + ".lock").exists()  # folder is left alone (it made it again, lockless)
    stop.set()
    th.join()
    from qoq.indexer import swap

    os.close(swap._ABANDONED.pop())  # (what this process's exit does)
    remove_stale(target)  # what the next writer of the path does first
    assert not tmp.exists() and not tmp.with_name(tmp.name + ".lock").exists()
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".store.zarr.")]


def test_strict_dumps_writes_what_strict_json_then_dumps_wrote():
    """The fast path (no walk without a NaN/Inf) must give the very text, or every store's state.json checksum
    would change: with and without NaN/Inf, nested, tuples, numpy floats."""
    import json
    import math

    from qoq.indexer.files import strict_dumps, strict_json

    cases = [{"a": [1, 2.5, "x"], "b": ("t", 3)}, {"n": math.nan, "deep": [{"i": -math.inf}, (1.0, math.inf)]},
             {"ids": [f"demo_{i}" for i in range(100)], "f": np.float64(0.25)}, [np.float64("nan"), 1], "s", 1.5]
    for obj in cases:
        for kw in ({"sort_keys": True, "separators": (",", ":")}, {"indent": 2, "sort_keys": True}, {}):
            assert strict_dumps(obj, **kw) == json.dumps(strict_json(obj), allow_nan=False, **kw)
    assert json.loads(strict_dumps({"x": math.nan})) == {"x": None}
