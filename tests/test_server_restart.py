"""kill -9 and restart on the same store loses nothing acknowledged; the store refuses another config."""
from __future__ import annotations

import signal
import subprocess
import sys

import grpc
import numpy as np
import pytest

from qoq.client import connect
from server_fixtures import artefacts, artefacts_h3, build_artefacts, start_subprocess  # noqa: F401


def test_sigkill_restart_keeps_acknowledged_pairs(artefacts, tmp_path):
    store = tmp_path / "store"
    proc, addr = start_subprocess(artefacts.index, store, "--insecure")
    try:
        c = connect(addr)
        acked = {}
        for t in artefacts.trajectories[:3]:
            s = c.open(t.trajectory_id)
            acked[t.trajectory_id] = [s.send(o, a) for o, a in zip(t.obs, t.action)]
            s.finish()
        half = artefacts.trajectories[3]
        s = c.open(half.trajectory_id)
        acked[half.trajectory_id] = [s.send(half.obs[i], half.action[i]) for i in range(5)]
        v = artefacts.validation[2]
        c.add_validation(v.trajectory_id, v.obs, v.action)
        gone = artefacts.trajectories[1].trajectory_id
        assert c.discard(gone).n_trajectories == 3  # (a discard is kept over a kill too)
        before = {r.trajectory_id: r for r in c.ranking()}
        assert gone not in before
        c.close()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    proc, addr = start_subprocess(artefacts.index, store, "--insecure")
    try:
        c = connect(addr)
        info = c.info()
        assert info.n_positive_trajectories == 3 and info.n_stored_pairs == sum(len(v) for v in acked.values())
        after = {r.trajectory_id: r for r in c.ranking()}
        assert after.keys() == before.keys() and info.n_discarded_trajectories == 1 and info.n_trajectories == 3
        with pytest.raises(grpc.RpcError) as e:
            c.get_trajectory(gone)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        for tid, r in before.items():
            assert after[tid].score == pytest.approx(r.score, abs=1e-9) and after[tid].n_pairs == r.n_pairs
        assert c.get_trajectory(artefacts.trajectories[0].trajectory_id).trajectory.finished
        # the open trajectory continues where it stopped, with the same window as an unbroken stream
        s = c.open(half.trajectory_id, start_step=5)
        rest = [s.send(half.obs[i], half.action[i]) for i in range(5, len(half))]
        assert rest[-1].n_pairs == len(half)
        assert s.send(half.obs[0], half.action[0], step=0).duplicate
        s.finish()
        with pytest.raises(grpc.RpcError) as e:  # the stored pairs' digests came back too
            c.score_pairs([(half.trajectory_id, 1, half.obs[2], half.action[1])])
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "already stored with another" in e.value.details()
        c.close()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()


def test_store_refuses_another_config(artefacts, tmp_path):
    from qoq.indexer.engine import Engine
    from qoq.indexer.errors import ConfigMismatch
    from qoq.server.core import LiveScorer

    other = build_artefacts(tmp_path / "other", history=2)
    store = tmp_path / "store"
    LiveScorer(Engine.load(artefacts.index), str(store)).close()
    with pytest.raises(ConfigMismatch, match=r"built with other settings \(.*history 1 -> 2") as e:
        LiveScorer(Engine.load(other.index), str(store))
    assert "checkpoint (digest)" in str(e.value)  # (what to rebuild, not a hash alone: the operations walkthrough)
    from qoq.indexer.config import config_differences

    a = Engine.load(artefacts.index).featurizer.config.to_dict()
    assert config_differences(a, {**a, "projector": {**a["projector"], "proj_dim": None}}) == [
        f"k {a['projector']['proj_dim']} -> exact"]
    assert config_differences(a, a) == []
    r = subprocess.run([sys.executable, "-m", "qoq.cli", "serve", "--index", str(other.index), "--store", str(store),
                        "--port", "0", "--insecure"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "config hash" in r.stderr and "listening" not in r.stdout


def test_reopened_history_window_continues_exactly(artefacts_h3, tmp_path):
    from qoq.indexer.engine import Engine
    from qoq.indexer.history import windows
    from qoq.server.core import LiveScorer

    t = artefacts_h3.trajectories[1]
    pairs = [(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))]
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"))
    first = [f.result(10) for f in sc.submit(pairs[:2])]
    sc.close()  # reopened with 2 < H=3 stored steps, then again with more than H
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"))
    mid = [f.result(10) for f in sc.submit(pairs[2:7])]
    sc.close()
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"))
    rest = [f.result(10) for f in sc.submit(pairs[7:])]
    sc.close()
    eng = Engine.load(artefacts_h3.index)
    want = eng.score_vectors(eng.featurize_windows(windows(t.obs, 3), t.action))
    np.testing.assert_allclose([r.score for r in first + mid + rest], want, atol=1e-6)
    got = np.array([r.score for r in first + mid + rest])
    assert rest[-1].running_mean == pytest.approx(got.mean(), abs=1e-12)  # the sums carry over restarts
    assert rest[-1].running_mean == pytest.approx(want.mean(), abs=1e-6)  # (micro-batch sizes pick BLAS kernels)


def test_a_restart_reads_the_store_block_by_block_to_the_same_state(artefacts, tmp_path, monkeypatch):
    """A start read every column whole and then copied the vectors into their buffer: twice the vectors in
    memory at the peak (3.3 GB for 1.6 GB of them: a scale review). Read in blocks of whole chunks, any block
    size gives the same rows, scores and digests (a resend is still told from another pair)."""
    import qoq.server.columns as columns_mod
    import qoq.server.store as store_mod
    from qoq.indexer.engine import Engine
    from qoq.indexer.errors import InvalidInput
    from qoq.server.core import LiveScorer

    monkeypatch.setattr(columns_mod, "CHUNK_BYTES", 8 << 10)  # (8 vectors a chunk: the 135 rows span many)
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"))
    futures = []
    for t in artefacts.trajectories:
        futures += sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])
    [f.result(30) for f in futures]
    means, vectors = sorted(sc.pairs.means()), sc.pairs.vectors.copy()
    sc.close()
    whole = store_mod.PairStore.read_blocks
    for block_bytes in (1 << 30, 1):  # one block; one chunk of rows per block
        monkeypatch.setattr(store_mod.PairStore, "read_blocks", lambda self, b=block_bytes: whole(self, b))
        sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"))
        try:
            blocks = list(sc.store.read_blocks(block_bytes))
            assert len(blocks) == (1 if block_bytes > 1 else 17) and sum(len(b["ids"]) for b in blocks) == 135
            assert sorted(sc.pairs.means()) == means and np.array_equal(sc.pairs.vectors, vectors)
            t = artefacts.trajectories[-1]
            assert sc.submit([(t.trajectory_id, 2, t.obs[2], t.action[2])])[0].result(30).duplicate
            with pytest.raises(InvalidInput, match="already stored with another"):
                sc.submit([(t.trajectory_id, 2, t.obs[3], t.action[2])])
        finally:
            sc.close()
