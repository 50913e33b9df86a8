"""The station's archive reader (qoq.client.archive, numpy alone) against qoq rank's (qoq.indexer.formats): the
same demos, or the same refusal, before anything is streamed. Found by a congruence hunt of the two readers."""
from __future__ import annotations

import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import synthetic_trajectories
from qoq.client.archive import ArchiveError, contexts, read_demos
from qoq.indexer.errors import InvalidInput
from qoq.indexer.storage import read_archive, write_zarr
from qoq.indexer.trajectory import Trajectory
from server_fixtures import InProcess, artefacts, artefacts_h3  # noqa: F401


def _same(demos, trajs):
    assert [d[0] for d in demos] == [t.trajectory_id for t in trajs]
    for (_, o, a), t in zip(demos, trajs):
        np.testing.assert_array_equal(o, t.obs)
        np.testing.assert_array_equal(a, t.action)


def _h5(path, trajs, masks=None, extra=None):
    with h5py.File(path, "w") as f:
        for t in trajs:
            g = f.create_group(f"data/{t.trajectory_id}")
            g["obs/a"], g["obs/b"], g["actions"] = t.obs[:, :2], t.obs[:, 2:], t.action
            for k, v in (extra or {}).items():
                g[f"obs/{k}"] = v(len(t))
        for k, names in (masks or {}).items():
            f[f"mask/{k}"] = np.array([n.encode() for n in names])
    return path


def test_a_cut_out_demos_context_is_counted_and_a_malformed_one_refused_by_both_readers(tmp_path):
    trajs = synthetic_trajectories(3, t=6)
    cut = [Trajectory(t.trajectory_id, t.obs, t.action, context=np.ones((k, t.obs.shape[1]), np.float32) if k else None)
           for t, k in zip(trajs, (4, 0, 2))]
    p = write_zarr(tmp_path / "cut.zarr", cut)
    assert {k: len(v) for k, v in contexts(p).items()} == {trajs[0].trajectory_id: 4, trajs[2].trajectory_id: 2}
    got = contexts(p, last=3)
    assert sorted(got) == [trajs[0].trajectory_id, trajs[2].trajectory_id]
    assert got[trajs[0].trajectory_id].shape == (3, trajs[0].obs.shape[1]) and got[trajs[2].trajectory_id].shape[0] == 2
    assert contexts(write_zarr(tmp_path / "whole.zarr", trajs)) == {}
    assert contexts(_h5(tmp_path / "a.hdf5", trajs)) == {}
    import zarr

    zarr.open_group(str(p), mode="a")["meta/context_ends"][0] = 5  # (no longer fits data/context)
    with pytest.raises(ArchiveError, match="data/context .* do not fit"):
        contexts(p)
    with pytest.raises(InvalidInput, match="data/context .* do not fit"):
        read_archive(p)


def test_ids_the_server_refuses_are_refused_before_streaming_as_qoq_rank_refuses_an_empty_one(tmp_path):
    """The station reader streamed every other demo, then exit 2 (the server refused a control character or
    a 300-character id halfway through); an empty id was scored as the bare --prefix."""
    trajs = synthetic_trajectories(2, t=5)
    for bad, why in (("x\ny", "control character"), ("d" * 300, "at most 256"), ("", "must be non-empty")):
        odd = [Trajectory(bad, trajs[0].obs, trajs[0].action) if bad else trajs[0], trajs[1]]
        p = write_zarr(tmp_path / f"ids{len(bad)}.zarr", odd)
        if not bad:  # (write_zarr refuses an empty id itself: edit the store)
            import zarr

            zarr.open_group(str(p), mode="a")["meta/trajectory_id"][0] = ""
            with pytest.raises(InvalidInput):
                read_archive(p)
        with pytest.raises(ArchiveError, match=why):
            read_demos(p)


def test_external_links_filter_keys_and_a_group_named_action_read_as_qoq_rank_reads_them(tmp_path):
    trajs = synthetic_trajectories(4, t=5)
    p = _h5(tmp_path / "a.hdf5", trajs, {"train": [t.trajectory_id for t in trajs[::2]]})
    _same(read_demos(p, filter_key="train"), read_archive(p, filter_key="train"))
    assert [d[0] for d in read_demos(p, filter_key="train")] == [t.trajectory_id for t in trajs[::2]]
    for fk, why in (("nope", "no filter key mask/nope"),):
        with pytest.raises(ArchiveError, match=why):
            read_demos(p, filter_key=fk)
    with pytest.raises(ArchiveError, match="not zarr stores"):
        read_demos(write_zarr(tmp_path / "z.zarr", trajs), filter_key="train")

    other = _h5(tmp_path / "other.hdf5", trajs)
    linked = _h5(tmp_path / "linked.hdf5", trajs)
    with h5py.File(linked, "a") as f:
        del f[f"data/{trajs[1].trajectory_id}/obs/b"]
        f[f"data/{trajs[1].trajectory_id}/obs/b"] = h5py.ExternalLink(str(other), f"data/{trajs[1].trajectory_id}/obs/b")
    with pytest.raises(InvalidInput, match="another file"):
        read_archive(linked)
    with pytest.raises(ArchiveError, match="another file"):
        read_demos(linked)

    import zarr

    z = write_zarr(tmp_path / "actions.zarr", trajs)
    root = zarr.open_group(str(z), mode="a")
    root["data/actions"] = root["data/action"][...]
    del root["data/action"]
    root.create_group("data/action")  # (a stray group of that name: the actions are data/actions)
    _same(read_demos(z), read_archive(z))


def _stream(addr, archive, *extra):
    return subprocess.run([sys.executable, "-m", "qoq.cli", "stream", "--server", addr, "--archive", str(archive),
                           "--hz", "0", "--quiet", *map(str, extra)], capture_output=True, text=True, timeout=120)


def test_qoq_stream_sends_cut_out_demos_contexts_and_scores_them_as_offline(artefacts_h3, tmp_path):
    """Their data/context gave qoq rank's first windows; a stream started at step 0 with none: streamed scores
    differed from qoq rank's by up to 0.074 (history 3), without a word (then it was refused). Step 0 carries
    the context now; --ignore-context streams without it."""
    from qoq.indexer.engine import Engine

    trajs = artefacts_h3.trajectories[:3]
    cut = [Trajectory(t.trajectory_id, t.obs[k:], t.action[k:], context=t.obs[:k] if k else None)
           for t, k in zip(trajs, (3, 1, 0))]
    p = write_zarr(tmp_path / "cut.zarr", cut)
    _, scores = Engine.load(artefacts_h3.index).rank(cut, budget=1)
    want = np.split(scores, np.cumsum([len(t) for t in cut])[:-1])
    s = InProcess(artefacts_h3.index, tmp_path / "store")
    try:
        for extra, prefix in (((), ""), (("--ignore-context",), "plain_")):
            r = _stream(s.addr, p, "--prefix", prefix, *extra) if prefix else _stream(s.addr, p)
            assert r.returncode == 0, r.stderr
            for t, w in zip(cut, want):
                got = [q.score for q in s.client.get_trajectory(prefix + t.trajectory_id, include_pairs=True).pairs]
                if not prefix or t.context is None:
                    np.testing.assert_allclose(got, w, rtol=0, atol=1e-6, err_msg=prefix + t.trajectory_id)
                else:  # without its context the first history - 1 windows differ
                    assert np.abs(np.asarray(got[:2]) - w[:2]).max() > 1e-4
        assert s.client.info().n_stored_pairs == 2 * sum(len(t) for t in cut)
    finally:
        s.close()


def test_qoq_stream_reads_the_index_keys_when_an_unused_default_key_is_unreadable(tmp_path):
    """The default keys (every low-dim one) were read first, and an unused key of strings ended qoq stream
    (exit 2) before it asked the server which keys its index takes; qoq rank read the index's keys."""
    from server_fixtures import train_index_rank

    trajs = synthetic_trajectories(4, t=7)
    p = _h5(tmp_path / "a.hdf5", trajs, extra={"note": lambda n: np.array([b"x"] * n)})
    with pytest.raises(ArchiveError):
        read_demos(p)  # (the default keys)
    ix, want = train_index_rank(tmp_path, p, "a,b", steps=10, proj_dim=32)
    s = InProcess(ix, tmp_path / "store")
    try:
        r = _stream(s.addr, p)
        assert r.returncode == 0, r.stderr
        got = {t.trajectory_id: t.score for t in s.client.ranking()}
        assert got.keys() == want.keys() and all(abs(got[k] - want[k]) < 1e-6 for k in want)
        r = _stream(s.addr, p, "--prefix", "x" * 300)
        assert r.returncode == 2 and "with --prefix" in r.stderr and "at most 256" in r.stderr
        assert s.client.info().n_trajectories == len(trajs)  # (nothing streamed)
    finally:
        s.close()


def test_qoq_stream_says_an_archive_error_at_once_without_waiting_for_a_server(tmp_path, monkeypatch, capsys):
    """Only an error of the observation arrays waits for the server's keys: a demo repeated (or empty, or a
    missing --filter-key) was held back behind a 10 s wait for a server that was not there (a review). Run in
    process, with the connect recorded (a bound on the subprocess's time failed on a starved machine)."""
    from qoq.cli import connection
    from qoq.cli.main import main

    trajs = synthetic_trajectories(2, t=5)
    p = write_zarr(tmp_path / "twice.zarr", trajs)
    import zarr

    zarr.open_group(str(p), mode="a")["meta/trajectory_id"][1] = trajs[0].trajectory_id
    connects: list[str] = []

    def connect(a, *rest, **kw):
        connects.append(a.server)
        raise AssertionError("connected before the archive was checked")
    monkeypatch.setattr(connection, "connect", connect)
    rc = main(["stream", "--server", "127.0.0.1:1", "--archive", str(p), "--hz", "0", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "appears twice" in err and connects == [], (rc, err, connects)


def test_qoq_stream_keeps_its_window_within_what_one_trajectory_may_queue(artefacts, tmp_path):
    """A --window over half the server's queue was refused again and again as back-pressure (each burst stored,
    then RESOURCE_EXHAUSTED): GetInfo says the queue's size, and qoq stream keeps to half of it."""
    s = InProcess(artefacts.index, tmp_path / "store", max_queue=8)
    try:
        info = s.client.info()
        assert (info.max_queue, info.max_batch) == (8, 256)
        r = _stream(s.addr, artefacts.archive, "--window", "50", "--limit", "2")
        assert r.returncode == 0, r.stderr
        assert "--window 50 is over half the server's queue (--max-queue 8)" in r.stderr and "--window 4" in r.stderr
        assert s.client.info().n_stored_pairs == sum(len(t) for t in artefacts.trajectories[:2])
    finally:
        s.close()
