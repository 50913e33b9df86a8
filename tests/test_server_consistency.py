"""The live scorer under concurrency and failure: reads racing new trajectories and validation updates,
a re-ranking job across a validation update, a failure after a durable append, approximate indexes."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.server.core import LiveScorer
from qoq.server.exceptions import Unavailable
from server_fixtures import artefacts, synth  # noqa: F401

O, A = np.zeros(5, np.float32), np.zeros(2, np.float32)


def _hold_featurizer(scorer: LiveScorer, fail: bool = True) -> threading.Event:
    """Park the batcher in its featurizer call until the returned event is set (then the batch fails:
    the test needs the queue, not the scores)."""
    release, feat = threading.Event(), scorer.engine.featurize_windows

    def held(w, a):
        release.wait(60)
        if fail:
            raise RuntimeError("held featurizer released")
        return feat(w, a)
    scorer.engine.featurize_windows = held
    return release


def test_ranking_and_info_while_stations_open_new_trajectories(artefacts, tmp_path):
    """submit adds trajectories under the queue lock alone; ranking/info iterated the same dict under
    the state lock: 'dictionary changed size during iteration' (INTERNAL on ListTrajectories, GetInfo,
    FinishTrajectory)."""
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"), max_queue=10**6)
    release = _hold_featurizer(sc)
    try:
        sc.submit([("first", 0, O, A)])  # the batcher holds this one: the rest stays queued
        for lo in range(0, 20_000, 1000):  # many trajectories, so one iteration spans thread switches
            sc.submit([(f"pre{i}", 0, O, A) for i in range(lo, lo + 1000)])
        stop, errors = threading.Event(), []

        def station():
            i = 0
            while not stop.is_set():
                sc.submit([(f"new{i}", 0, O, A)])
                i += 1
        th = threading.Thread(target=station)
        th.start()
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3:
                try:
                    sc.ranking()
                    sc.info()
                except RuntimeError as e:
                    errors.append(e)
                    break
        finally:
            stop.set()
            th.join()
        assert not errors
    finally:
        release.set()
        sc.close()


def _stream(sc: LiveScorer, trajs) -> None:
    for t in trajs:
        for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))]):
            f.result(30)


def test_get_trajectory_is_one_state_while_validation_changes(artefacts, tmp_path):
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        _stream(sc, artefacts.trajectories)
        val = artefacts.validation[2]
        stop, torn = threading.Event(), []

        def flip():
            while not stop.is_set():
                sc.add_validation("positive", val)
                sc.remove_validation("positive", val.trajectory_id)
        th = threading.Thread(target=flip)
        th.start()
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 4 and not torn:
                ts, pairs, *_ = sc.trajectory("demo_0")
                mean = float(np.mean([p[1] for p in pairs]))
                if abs(mean - ts.score) > 1e-9 or ts.n_pairs != len(pairs):
                    torn.append((ts.score, mean))
        finally:
            stop.set()
            th.join()
        assert not torn
    finally:
        sc.close()


def test_rerank_scores_against_the_validation_sets_it_started_with(artefacts, tmp_path):
    """A validation update between two chunks of a re-ranking job used to score the early chunks
    against the old sets and the rest against the new ones."""
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"), archive_roots=[str(artefacts.root)])
    try:
        _stream(sc, artefacts.trajectories[:1])
        before, _ = Engine.load(artefacts.index).rank(artefacts.trajectories, budget=4)
        job = sc.rerank(str(artefacts.archive), budget=4, chunk=2)
        next(job)  # progress 0: the job has taken its snapshot of the sets
        sc.add_validation("positive", artefacts.validation[2])
        *_, (kind, (ranking, budget, n_pairs)) = list(job)
        assert kind == "result" and budget == 4
        assert [r.trajectory_id for r in ranking] == [r.trajectory_id for r in before]
        np.testing.assert_allclose([r.score for r in ranking], [r.score for r in before], rtol=0, atol=1e-6)
        # the next job sees the update
        after = Engine.load(artefacts.index)
        after.add_validation([artefacts.validation[2]], "positive")
        want, _ = after.rank(artefacts.trajectories, budget=4)
        *_, (_, (again, _, _)) = list(sc.rerank(str(artefacts.archive), budget=4, chunk=2))
        np.testing.assert_allclose([r.score for r in again], [r.score for r in want], rtol=0, atol=1e-6)
        assert not np.allclose([r.score for r in again], [r.score for r in ranking])
    finally:
        sc.close()


def test_a_failure_after_the_durable_append_takes_the_scorer_out_of_service(artefacts, tmp_path, monkeypatch):
    """The batch is in the store, memory could not follow: answering from memory (or storing a resend)
    would diverge from the store -- a resend was stored twice and the store refused to reopen. Now the
    scorer says UNAVAILABLE until restarted, and after the restart the stored pair is there, once."""
    from qoq.server import pairs

    store = str(tmp_path / "store")
    sc = LiveScorer(Engine.load(artefacts.index), store)
    assert sc.submit([("t", 0, O, A)])[0].result(30).n_pairs == 1
    real = pairs.PairResult

    def broken(*a, **kw):  # the first thing built after the arrays are extended
        raise MemoryError("simulated")
    monkeypatch.setattr(pairs, "PairResult", broken)
    with pytest.raises(Unavailable, match="restart"):
        sc.submit([("t", 1, O, A)])[0].result(30)
    monkeypatch.setattr(pairs, "PairResult", real)
    for call in (lambda: sc.submit([("t", 1, O, A)]), lambda: sc.add_validation("positive", artefacts.validation[2]),
                 lambda: sc.remove_validation("positive", "val_0")):
        with pytest.raises(Unavailable):
            call()
    sc.close()
    sc = LiveScorer(Engine.load(artefacts.index), store)
    try:
        again = sc.submit([("t", 1, O, A), ("t", 2, O, A)])
        r1, r2 = (f.result(30) for f in again)
        assert (r1.step, r1.duplicate, r2.step, r2.duplicate, r2.n_pairs) == (1, True, 2, False, 3)
    finally:
        sc.close()


def test_add_validation_on_an_approximate_index_equals_a_rescoring(artefacts, tmp_path):
    """With IVF the stored maxes were raised by the exact product, while new pairs and a rescoring use
    the approximate search: stored scores differed from rescoring the stored vectors with the index."""
    from qoq.indexer.index import IndexConfig
    from qoq.indexer.scoring import pair_scores

    eng = Engine.load(artefacts.index)
    eng.add_validation(synth(10, True, seed=5, prefix="more"), "positive")
    eng.index.set_index_config(IndexConfig("ivf", nlist=4, nprobe=1))
    eng.save(tmp_path / "ivf")
    late = synth(12, True, seed=9, prefix="late")[-1]
    sc = LiveScorer(Engine.load(tmp_path / "ivf"), str(tmp_path / "store"))
    try:
        _stream(sc, artefacts.trajectories)
        sc.add_validation("positive", late)
        # (not a fresh Engine: an IVF trained on other vectors answers differently; this is the same index)
        want = pair_scores(sc.engine.index, sc.pairs.vectors)
        np.testing.assert_allclose(sc.pairs.scores, want, rtol=0, atol=1e-6)
        assert sc.engine.index.size("positive") > 200  # (enough vectors for IVF to be approximate)
        assert sc.info()["index_search"] == "ivf, nlist 4, nprobe 1"  # (GetInfo says the search is approximate)
    finally:
        sc.close()


def test_stopping_an_aio_server_closes_its_event_loop(artefacts, tmp_path):
    from server_fixtures import InProcess

    s = InProcess(artefacts.index, tmp_path / "store", aio=True)
    loop = s.running.loop
    s.close()
    assert loop.is_closed()



def test_a_batch_that_outlives_close_is_not_stored_after_the_store_is_released(artefacts, tmp_path):
    """close() waited 10 s for the batcher, then closed the store (releasing its lock) while a slow
    batch could still append to it -- and a second server may already own the folder."""
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    sc.CLOSE_TIMEOUT = 0.2
    release = _hold_featurizer(sc, fail=False)
    fut = sc.submit([("late", 0, O, A)])[0]
    time.sleep(0.3)  # the batcher is inside the held featurizer call
    sc.close()
    release.set()
    with pytest.raises(Unavailable, match="shutting down"):
        fut.result(30)
    again = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        assert again.store.state.n_pairs == 0 and again.info()["n_stored_pairs"] == 0
    finally:
        again.close()


def test_streams_are_not_held_up_by_in_process_featurizing_when_a_child_featurizes(artefacts, tmp_path):
    """With a featurizer child the batcher still took the in-process featurizer's lock, so a
    RerankArchive or AddValidation chunk featurizing in process stalled every stream."""
    eng = Engine.load(artefacts.index)

    class Child:  # stands in for server/featproc.FeaturizerProcess
        def featurize_windows(self, w, a):
            return eng.featurize_windows(w, a)

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"), featurizer=Child())
    try:
        with sc.featurize_lock:  # what a rerank chunk holds while it featurizes in process
            t = artefacts.trajectories[0]
            futs = sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(4)])
            assert [f.result(10).n_pairs for f in futs] == [1, 2, 3, 4]
    finally:
        sc.close()


def test_finish_after_close_leaves_the_store_to_whoever_owns_it_now(artefacts, tmp_path):
    """After close (the store's lock released) a FinishTrajectory rewrote state.json with this scorer's
    older state: a second server's acknowledged pairs were gone on reopen."""
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    sc.submit([("t", 0, O, A)])[0].result(30)
    sc.close()
    second = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        second.submit([("u", 0, O, A)])[0].result(30)
        second.store.flush()
        with pytest.raises(Unavailable, match="shutting down"):
            sc.finish("t")
        assert second.store.state.n_pairs == 2
    finally:
        second.close()
    again = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        assert again.store.state.n_pairs == 2
    finally:
        again.close()


@pytest.mark.parametrize("aio", [False, True])
def test_a_cut_validation_demo_added_live_with_its_context_gives_the_offline_vectors(tmp_path, aio):
    """AddValidation could not carry a cut demo's context (the observations before its first step), so with
    history > 1 its first windows repeated obs[0]: other vectors than `qoq index build` gives the same demo
    (the recommended grasp-and-move validation set is cut; the default transformer has history 8)."""
    import asyncio

    from qoq.client.aio import connect as aconnect
    from qoq.indexer.engine import Engine
    from qoq.indexer.trajectory import Trajectory
    from server_fixtures import InProcess, build_artefacts

    art = build_artefacts(tmp_path / "art", history=3)
    t = art.validation[2]
    cut = Trajectory("cut", t.obs[5:], t.action[5:], context=t.obs[:5])
    offline = Engine.load(art.index).featurize([cut]).vectors
    srv = InProcess(art.index, tmp_path / "store", aio=aio)
    try:
        if aio:
            async def add():
                c = await aconnect(srv.addr)
                try:
                    return await c.add_validation("cut", cut.obs, cut.action, context=cut.context)
                finally:
                    await c.close()
            r = asyncio.run(add())
        else:
            r = srv.client.add_validation("cut", cut.obs, cut.action, context=cut.context)
        assert r.n_vectors == len(cut.obs)
        live = srv.scorer.engine.index.vectors("positive")[-len(cut.obs):]
        np.testing.assert_allclose(live, offline, atol=1e-5)
        srv.client.add_validation("", cut.obs, cut.action, validation_id="uncut")  # without: the first H-1 differ
        bare = srv.scorer.engine.index.vectors("positive")[-len(cut.obs):]
        assert not np.allclose(bare[:2], offline[:2], atol=1e-3) and np.allclose(bare[2:], offline[2:], atol=1e-5)
        with pytest.raises(ValueError, match="context must be an array"):
            srv.client.add_validation("bad", cut.obs, cut.action, context=cut.context[:, :2])
    finally:
        srv.close()
