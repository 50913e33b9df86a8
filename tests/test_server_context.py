"""A demo cut from a longer recording streams with its context (``Pair.context`` on step 0): with a policy of
history 3 its first windows reach back into the observations before it, as offline ranking of an archive with
a ``data/context`` does -- through a restart too."""
from __future__ import annotations

import threading

import grpc
import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.indexer.errors import InvalidInput
from qoq.indexer.trajectory import Trajectory
from qoq.server.core import LiveScorer
from server_fixtures import InProcess, artefacts_h3  # noqa: F401


def _cut(trajs, lead=(3, 1, 0)):
    return [Trajectory(t.trajectory_id, t.obs[k:], t.action[k:], context=t.obs[:k] if k else None)
            for t, k in zip(trajs, lead)]


def _offline(index, cut):
    eng = Engine.load(index)
    _, scores = eng.rank(cut, budget=1)
    return np.split(scores, np.cumsum([len(t) for t in cut])[:-1])


def _submit(sc, t, steps, with_context=True):
    ctx = t.context if with_context and t.context is not None else None
    return [f.result(60) for f in sc.submit([(t.trajectory_id, s, t.obs[s], t.action[s],
                                               *([ctx] if s == 0 and ctx is not None else [])) for s in steps])]


def test_streamed_with_its_context_a_cut_demo_scores_as_offline_through_a_restart(artefacts_h3, tmp_path):
    cut = _cut(artefacts_h3.trajectories[:3])  # contexts of 3 (more than history - 1), 1 (fewer), none
    want = _offline(artefacts_h3.index, cut)
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"))
    try:
        got = {t.trajectory_id: [r.score for r in _submit(sc, t, [0])] for t in cut}  # step 0 only, then a restart
    finally:
        sc.close()
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"))  # windows rebuilt from the store
    try:
        for t, w in zip(cut, want):
            got[t.trajectory_id] += [r.score for r in _submit(sc, t, range(1, len(t)))]
            np.testing.assert_allclose(got[t.trajectory_id], w, rtol=0, atol=1e-6, err_msg=t.trajectory_id)
        # a resend of step 0 with the same context, or none, is a duplicate; another context is refused
        assert _submit(sc, cut[0], [0])[0].duplicate and _submit(sc, cut[0], [0], with_context=False)[0].duplicate
        other = Trajectory(cut[0].trajectory_id, cut[0].obs, cut[0].action, context=cut[0].context + 1)
        with pytest.raises(InvalidInput, match="step 0 is already stored with another context"):
            _submit(sc, other, [0])
        with pytest.raises(InvalidInput, match="already stored without a context"):
            _submit(sc, Trajectory(cut[2].trajectory_id, cut[2].obs, cut[2].action, context=cut[1].context), [0])
    finally:
        sc.close()
    # without its context the same demo scores otherwise (what the stream did before)
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store2"))
    try:
        plain = [r.score for r in _submit(sc, cut[0], range(len(cut[0])), with_context=False)]
        assert np.abs(np.asarray(plain[:2]) - want[0][:2]).max() > 1e-4
        np.testing.assert_allclose(plain[2:], want[0][2:], atol=1e-6)
    finally:
        sc.close()


def test_a_step_0_stored_without_a_context_drops_one_a_failed_step_0_left(artefacts_h3, tmp_path):
    """The context is written before its step 0 is queued; a step 0 that failed (not stored) must not lend it
    to the step 0 stored later under that id without one (after a restart the windows read it back)."""
    from qoq.server.contexts import ContextFiles

    t = _cut(artefacts_h3.trajectories[:1])[0]
    plain, store, dim = Trajectory(t.trajectory_id, t.obs, t.action), tmp_path / "store", t.obs.shape[1]
    eng = Engine.load(artefacts_h3.index)
    real, fail = eng.featurize_windows, [True]

    def once(w, a):  # the first micro-batch's gradients are not finite: its pair fails
        v = real(w, a)
        if fail.pop() if fail else False:
            v[:] = np.nan
        return v
    eng.featurize_windows = once
    sc = LiveScorer(eng, str(store))
    try:
        with pytest.raises(InvalidInput, match="not finite"):
            sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0], t.context)])[0].result(60)
        assert ContextFiles(store).read(t.trajectory_id, dim) is not None  # (written before it was queued)
        got = [r.score for r in _submit(sc, plain, [0])]
        assert ContextFiles(store).read(t.trajectory_id, dim) is None
    finally:
        sc.close()
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    try:
        got += [r.score for r in _submit(sc, plain, range(1, len(plain)))]
    finally:
        sc.close()
    np.testing.assert_allclose(got, _offline(artefacts_h3.index, [plain])[0], rtol=0, atol=1e-6)


def test_bad_contexts_are_invalid_argument_and_store_nothing(artefacts_h3, tmp_path):
    t = artefacts_h3.trajectories[0]
    o, a = t.obs[0].tolist(), t.action[0].tolist()
    s = InProcess(artefacts_h3.index, tmp_path / "store")
    try:
        for step, ctx, why in ((1, o, "only step 0 may carry a context"),
                               (0, o[:-1], "not a whole number of observations"),
                               (0, [float("nan")] * len(o), "context contains NaN/Inf")):
            with pytest.raises(grpc.RpcError) as e:
                s.client.stub.ScorePairs(_request(t.trajectory_id, step, o, a, ctx), metadata=s.client.metadata)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and why in e.value.details()
        assert s.client.info().n_stored_pairs == 0
        # the clients send it with step 0 alone, and check its shape before sending
        with s.client.open("c", context=np.stack([t.obs[0], t.obs[1]])) as st:
            st.send(t.obs[0], t.action[0])
            st.send(t.obs[1], t.action[1])
        with pytest.raises(ValueError, match="whole number of observations"):
            s.client.open("d", context=np.zeros(len(o) + 1)).send(t.obs[0], t.action[0])
    finally:
        s.close()


def _request(tid, step, obs, action, context):
    from qoq.proto.qoq.v1 import qoq_pb2 as pb

    return pb.ScorePairsRequest(pairs=[pb.Pair(trajectory_id=tid, step=step, obs=obs, action=action, context=context)])


def test_every_step_0_of_a_call_is_checked_against_the_context_it_sets(artefacts_h3, tmp_path):
    """A second step 0 of a trajectory in one call was answered as a duplicate whatever its context (the review:
    'none, then some' lost the context without a word)."""
    t = artefacts_h3.trajectories[0]
    a, b = t.obs[:2], t.obs[2:4]
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(tmp_path / "store"))
    p0 = (t.obs[0], t.action[0])
    try:
        for tid, first, second, why in (("ab", a, b, "with another context"), ("na", None, a, "without a context")):
            with pytest.raises(InvalidInput, match=why):
                sc.submit([(tid, 0, *p0, *([first] if first is not None else [])), (tid, 0, *p0, second)])
        r = [f.result(60) for f in sc.submit([("aa", 0, *p0, a), ("aa", 0, *p0, a), ("aa", 0, *p0)])]
        assert [x.duplicate for x in r] == [False, True, True]
        with pytest.raises(InvalidInput, match="without a context"):  # (stored without one)
            sc.submit([("plain", 0, *p0)])[0].result(60)
            sc.submit([("plain", 0, *p0), ("plain", 0, *p0, b)])
    finally:
        sc.close()


def test_a_trajectory_whose_window_cannot_be_read_fails_alone(artefacts_h3, tmp_path):
    """A damaged context file (or store rows) failed every pair of the micro-batch it was read for, other
    stations' too (the review); a damaged one of a stored trajectory is named when the store opens."""
    from qoq.indexer.errors import CorruptArtefact
    from qoq.server.contexts import DIR

    cut = _cut(artefacts_h3.trajectories[:2], (3, 0))
    store = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    try:
        _submit(sc, cut[0], [0])
        _submit(sc, cut[1], [0])
    finally:
        sc.close()
    (f,) = (store / DIR).iterdir()
    f.write_text(f.read_text()[:-5])
    with pytest.raises(CorruptArtefact, match="the context of trajectory .* is unreadable"):
        LiveScorer(Engine.load(artefacts_h3.index), str(store))
    f.unlink()
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    real = sc._read_window

    def read(t):
        if t.id == cut[0].trajectory_id:
            raise CorruptArtefact("its obs rows are unreadable")
        return real(t)
    sc._read_window = read
    try:
        sc.featurize_lock.acquire()  # (both in one micro-batch)
        held = sc.submit([("held", 0, cut[1].obs[0], cut[1].action[0])])
        while len(sc._queue):
            threading.Event().wait(0.01)
        futs = sc.submit([(t.trajectory_id, 1, t.obs[1], t.action[1]) for t in cut])
        sc.featurize_lock.release()
        with pytest.raises(CorruptArtefact, match="unreadable"):
            futs[0].result(60)
        assert futs[1].result(60).n_pairs == 2 and held[0].result(60).n_pairs == 1
    finally:
        if sc.featurize_lock.locked():
            sc.featurize_lock.release()
        sc.close()


def test_a_store_folder_with_contexts_is_a_pair_store_and_one_with_other_files_there_is_not(tmp_path):
    from qoq.server.contexts import ContextFiles
    from qoq.server.storedir import is_pair_store

    d = tmp_path / "store"
    d.mkdir()
    (d / "lock").touch()
    ContextFiles(d).write("t", np.zeros((2, 3), np.float32))  # (a store that died before its first commit)
    assert is_pair_store(d) and ContextFiles(d).read("t", 3).shape == (2, 3)
    (d / "contexts" / "notes.txt").write_text("mine")
    assert not is_pair_store(d)


def test_the_temp_file_of_a_context_write_a_kill_cut_short_is_swept_at_open(artefacts_h3, tmp_path):
    from qoq.server.contexts import DIR

    store = tmp_path / "store"
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    try:
        (t,) = _cut(artefacts_h3.trajectories[:1], lead=(2,))
        _submit(sc, t, [0])
    finally:
        sc.close()
    (f,) = (store / DIR).iterdir()
    stale = f.with_name(f".{f.name}.4242-0badc0de.tmp")
    stale.write_text('{"trajectory_id": "t", "cont')  # (killed mid-write)
    older = f.with_name(f".{f.name}.tmp")  # (the temp name before it held the writer's pid)
    older.write_text('{"trajectory_id": "t", "cont')
    mine = store / DIR / ".notes"
    mine.write_text("not a temp file of ours")
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    try:
        assert not stale.exists() and not older.exists() and mine.exists() and f.exists()
        assert _submit(sc, t, [0])[0].duplicate  # (the context still reads)
    finally:
        sc.close()


def test_a_discarded_trajectorys_context_goes_with_it_and_at_open_if_a_kill_kept_it(artefacts_h3, tmp_path):
    """A discarded id takes no pair again and GetTrajectory does not find it: its context file stayed for good."""
    import hashlib

    from qoq.server.contexts import DIR

    store = tmp_path / "store"
    kept, gone = _cut(artefacts_h3.trajectories[:2], lead=(2, 2))
    f = store / DIR / f"{hashlib.sha256(gone.trajectory_id.encode()).hexdigest()}.json"
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    try:
        _submit(sc, kept, [0])
        _submit(sc, gone, range(3))
        assert f.exists() and len(list((store / DIR).iterdir())) == 2
        saved = f.read_bytes()
        sc.discard(gone.trajectory_id, timeout=60)
        assert not f.exists() and len(list((store / DIR).iterdir())) == 1
    finally:
        sc.close()
    f.write_bytes(saved)  # (as if a kill came between the discard's record and the file's removal)
    sc = LiveScorer(Engine.load(artefacts_h3.index), str(store))
    try:
        assert not f.exists() and len(list((store / DIR).iterdir())) == 1
        got = [r.score for r in _submit(sc, kept, range(1, len(kept)))]  # (its first windows read its context)
        np.testing.assert_allclose(got, _offline(artefacts_h3.index, [kept])[0][1:], rtol=0, atol=1e-6)
    finally:
        sc.close()
