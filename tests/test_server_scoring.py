"""Congruence with the in-process Engine, several stations, histories, validation updates."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.indexer.history import windows
from server_fixtures import InProcess, artefacts, artefacts_h3, server, synth  # noqa: F401


def _stream_all(client, trajs, prefix=""):
    out = {}
    for t in trajs:
        s = client.open(prefix + t.trajectory_id)
        out[t.trajectory_id] = [s.send(o, a) for o, a in zip(t.obs, t.action)]
        s.finish()
    return out


def _offline(index_dir, trajs):
    eng = Engine.load(index_dir)
    ranking, scores = eng.rank(trajs, budget=len(trajs) // 2)
    return eng, ranking, np.split(scores, np.cumsum([len(t) for t in trajs])[:-1])


def test_stream_matches_engine_rank(server, artefacts):
    trajs = artefacts.trajectories
    got = _stream_all(server.client, trajs)
    _, ranking, scores = _offline(artefacts.index, trajs)
    for t, s in zip(trajs, scores):
        np.testing.assert_allclose([r.score for r in got[t.trajectory_id]], s, rtol=0, atol=1e-6)
        np.testing.assert_allclose(got[t.trajectory_id][-1].running_mean, s.mean(), atol=1e-6)
        assert got[t.trajectory_id][-1].n_pairs == len(t)
    listed = server.client.ranking()
    assert [r.trajectory_id for r in listed] == [r.trajectory_id for r in ranking]
    np.testing.assert_allclose([r.score for r in listed], [r.score for r in ranking], atol=1e-6)
    assert [r.in_budget for r in listed] == [r.selected for r in ranking]
    f = server.client.finish(trajs[0].trajectory_id)
    want = next(r for r in ranking if r.trajectory_id == trajs[0].trajectory_id)
    assert (f.trajectory.rank, f.trajectory.in_budget, f.n_trajectories) == (want.rank, want.selected, len(trajs))


def test_discard_drops_a_take_from_ranking_budget_and_counts(server, artefacts):
    """An operator throws a take away: it leaves the ranking, the budget and the counts, its id takes
    no pairs (new or resent), and the others' ranks close up."""
    import grpc
    import pytest

    from qoq.indexer.scoring import default_budget
    from server_fixtures import rpc_code

    c, trajs = server.client, artefacts.trajectories[:4]
    _stream_all(c, trajs[:3])
    s = c.open(trajs[3].trajectory_id)  # one still being recorded
    for i in range(3):
        s.send(trajs[3].obs[i], trajs[3].action[i])
    s.close()
    bad = trajs[1].trajectory_id
    r = c.discard(bad)
    assert (r.trajectory_id, r.n_pairs, r.n_trajectories, r.budget) == (bad, len(trajs[1]), 3, default_budget(3))
    listed = c.ranking()
    assert bad not in [t.trajectory_id for t in listed] and [t.rank for t in listed] == [1, 2, 3]
    _, want, _ = _offline(artefacts.index, [t for t in trajs[:3] if t.trajectory_id != bad])
    done = {t.trajectory_id: t for t in listed}
    for w in want:
        assert abs(done[w.trajectory_id].score - w.score) < 1e-6
    info = c.info()
    assert (info.n_trajectories, info.n_open_trajectories, info.n_discarded_trajectories) == (3, 1, 1)
    assert info.n_discarded_pairs == len(trajs[1]) and info.n_stored_pairs > len(trajs[1])  # (its rows stay)
    assert info.index_search == "flat, exact"
    assert c.discard(trajs[3].trajectory_id).n_trajectories == 2  # an open one too
    S = grpc.StatusCode
    assert rpc_code(c.get_trajectory, bad) == S.NOT_FOUND and rpc_code(c.discard, bad) == S.NOT_FOUND
    with pytest.raises(grpc.RpcError) as e:
        c.score_pairs([(bad, len(trajs[1]), trajs[1].obs[0], trajs[1].action[0])])
    assert e.value.code() == S.INVALID_ARGUMENT and "was discarded" in e.value.details()
    assert rpc_code(c.score_pairs, [(bad, 0, trajs[1].obs[0], trajs[1].action[0])]) == S.INVALID_ARGUMENT
    assert rpc_code(c.add_validation, bad, stored=True) == S.NOT_FOUND
    assert rpc_code(c.discard, "nope") == S.NOT_FOUND and rpc_code(c.discard, "") == S.INVALID_ARGUMENT


def test_concurrent_stations_and_batch(server, artefacts):
    trajs = artefacts.trajectories
    results: dict = {}

    def station(ts):
        results.update(_stream_all(server.client, ts))

    threads = [threading.Thread(target=station, args=(trajs[k::4],)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    _, _, scores = _offline(artefacts.index, trajs)
    for t, s in zip(trajs, scores):
        np.testing.assert_allclose([r.score for r in results[t.trajectory_id]], s, atol=1e-6)
    # ScorePairs (unary batch) agrees too, and mixes trajectories in one call
    pairs = [(f"b_{t.trajectory_id}", i, t.obs[i], t.action[i]) for i in range(3) for t in trajs[:3]]
    got = server.client.score_pairs(pairs)
    for r, (tid, i, _, _) in zip(got, pairs):
        k = [t.trajectory_id for t in trajs].index(tid[2:])
        assert r.step == i and abs(r.score - scores[k][i]) < 1e-6


def test_history_window_matches_offline(artefacts_h3, tmp_path):
    s = InProcess(artefacts_h3.index, tmp_path / "store")
    try:
        trajs = artefacts_h3.trajectories[:3]
        got = _stream_all(s.client, trajs)
        eng = Engine.load(artefacts_h3.index)
        assert eng.history == 3
        for t in trajs:
            want = eng.score_vectors(eng.featurize_windows(windows(t.obs, 3), t.action))
            np.testing.assert_allclose([r.score for r in got[t.trajectory_id]], want, atol=1e-6)
    finally:
        s.close()


def test_duplicates_are_idempotent(server, artefacts):
    t = artefacts.trajectories[0]
    c = server.client
    first = c.score_pairs([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(4)])
    again = c.score_pairs([(t.trajectory_id, 2, t.obs[2], t.action[2]), (t.trajectory_id, 4, t.obs[4], t.action[4])])
    assert again[0].duplicate and again[0].score == first[2].score and again[0].n_pairs in (4, 5)
    assert not again[1].duplicate and again[1].n_pairs == 5
    assert c.get_trajectory(t.trajectory_id).trajectory.n_pairs == 5


def _rescore_from_scratch(index_dir, trajs, add_pos=(), add_neg=(), drop_pos=()):
    eng = Engine.load(index_dir)
    for tid in drop_pos:
        eng.index.remove(tid, "positive")
    if add_pos:
        eng.add_validation(add_pos, "positive")
    if add_neg:
        eng.add_validation(add_neg, "negative")
    ranking, _ = eng.rank(trajs, budget=len(trajs) // 2)
    return ranking


def _assert_ranking(client, ranking):
    listed = client.ranking()
    assert [r.trajectory_id for r in listed] == [r.trajectory_id for r in ranking]
    np.testing.assert_allclose([r.score for r in listed], [r.score for r in ranking], atol=1e-6)


def test_validation_add_remove_rescores_exactly(server, artefacts):
    trajs, val, neg = artefacts.trajectories, artefacts.validation, artefacts.negative
    c = server.client
    _stream_all(c, trajs)
    r = c.add_validation(val[2].trajectory_id, val[2].obs, val[2].action, "positive")
    assert r.n_vectors == len(val[2]) and r.n_positive_trajectories == 3
    _assert_ranking(c, _rescore_from_scratch(artefacts.index, trajs, add_pos=[val[2]]))
    for n in neg:
        c.add_validation(n.trajectory_id, n.obs, n.action, "negative")
    _assert_ranking(c, _rescore_from_scratch(artefacts.index, trajs, add_pos=[val[2]], add_neg=neg))
    c.remove_validation("val_0", "positive")
    _assert_ranking(c, _rescore_from_scratch(artefacts.index, trajs, add_pos=[val[2]], add_neg=neg, drop_pos=["val_0"]))
    c.remove_validation(neg[0].trajectory_id, "negative")
    c.remove_validation(neg[1].trajectory_id, "negative")
    _assert_ranking(c, _rescore_from_scratch(artefacts.index, trajs, add_pos=[val[2]], drop_pos=["val_0"]))
    # a stored trajectory as validation uses its stored vectors
    c.add_validation(trajs[0].trajectory_id, stored=True, validation_id="from_store")
    info = c.info()
    assert info.n_positive_trajectories == 3 and info.n_stored_pairs == sum(len(t) for t in trajs)
    pairs = c.get_trajectory(trajs[0].trajectory_id, include_pairs=True).pairs
    np.testing.assert_allclose([p.pos_max for p in pairs], 1.0, atol=1e-5)  # each vector is in the set now


def test_rerank_archive(server, artefacts):
    progress = []
    res = server.client.rerank(str(artefacts.archive), on_progress=progress.append)
    eng = Engine.load(artefacts.index)
    ranking, _ = eng.rank(artefacts.trajectories)
    assert [r.trajectory_id for r in res.ranking] == [r.trajectory_id for r in ranking]
    np.testing.assert_allclose([r.score for r in res.ranking], [r.score for r in ranking], atol=1e-6)
    assert progress[-1].done_pairs == progress[-1].total_pairs == res.n_pairs
    # the client reads the call to its status: returning at the result left it to be cancelled when
    # collected, and the asyncio server logged a traceback for the status it could not send
    import grpc

    calls, real = [], server.client.stub.RerankArchive
    server.client.stub.RerankArchive = lambda *a, **kw: calls.append(real(*a, **kw)) or calls[-1]
    try:
        server.client.rerank(str(artefacts.archive))
    finally:
        server.client.stub.RerankArchive = real
    assert calls[0].done() and calls[0].code() == grpc.StatusCode.OK


def test_info_and_paging(server, artefacts):
    c = server.client
    _stream_all(c, artefacts.trajectories[:5])
    info = c.info()
    assert info.proj_dim == 256
    assert (info.obs_dim, info.action_dim, info.history, info.n_trajectories) == (5, 2, 1, 5)
    assert info.config_hash == Engine.load(artefacts.index).config_hash
    p1 = c.list_trajectories(page_size=2)
    p2 = c.list_trajectories(page_size=2, page_token=p1.next_page_token)
    assert p1.total == 5 and len(p1.trajectories) == 2 and p2.trajectories[0].rank == 3
    assert len(c.list_trajectories(top_n=3).trajectories) == 3


def test_paging_by_cursor_lists_each_unchanged_trajectory_once_while_trajectories_open(server, artefacts):
    """Offset tokens shifted when a trajectory opened above the page boundary: the next page
    repeated the last entry of the one before. A cursor page continues after that entry."""
    c = server.client
    trajs = artefacts.trajectories[:5]
    _stream_all(c, trajs)
    first = c.list_trajectories(page_size=2)
    best = first.trajectories[0]
    t = next(t for t in trajs if t.trajectory_id == best.trajectory_id)
    _stream_all(c, [t], prefix="!")  # the same pairs under an id that sorts first: ranks above the cursor
    seen, token = [e.trajectory_id for e in first.trajectories], first.next_page_token
    while token:
        r = c.list_trajectories(page_size=2, page_token=token)
        seen += [e.trajectory_id for e in r.trajectories]
        token = r.next_page_token
    assert sorted(seen) == sorted(t.trajectory_id for t in trajs)  # none twice, none missed
    assert c.list_trajectories().trajectories[0].trajectory_id == "!" + best.trajectory_id
    assert [e.trajectory_id for e in c.ranking(page_size=2)] == [e.trajectory_id for e in c.list_trajectories().trajectories]
    top = c.list_trajectories(top_n=3, page_size=2)
    assert len(c.list_trajectories(top_n=3, page_size=2, page_token=top.next_page_token).trajectories) == 1


def test_pipelined_batcher_survives_featurizer_failures(artefacts_h3, tmp_path):
    """Featurize (stage 1) and commit (stage 2) overlap; a failing micro-batch drops the later
    staged steps of its trajectories, which are resent: each pair is stored once, windows stay exact."""
    from qoq.server.core import LiveScorer

    class Flaky:
        def __init__(self, eng):
            self.eng, self.calls, self.lock = eng, 0, threading.Lock()

        def featurize_windows(self, w, a):
            with self.lock:
                self.calls += 1
                if self.calls % 4 == 0:
                    raise RuntimeError("injected featurizer failure")
            return self.eng.featurize_windows(w, a)

    eng = Engine.load(artefacts_h3.index)
    sc = LiveScorer(eng, str(tmp_path / "store"), featurizer=Flaky(Engine.load(artefacts_h3.index)))
    trajs = artefacts_h3.trajectories[:4]
    errors = []

    def station(t):
        step = 0
        try:
            while step < len(t):
                hi = min(len(t), step + 3)  # three pairs in flight
                futs = sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(step, hi)])
                for f in futs:
                    try:
                        f.result(30)
                    except Exception:  # noqa: BLE001 -- resend from the first pair not stored
                        break
                    step += 1
        except Exception as e:  # noqa: BLE001
            errors.append(repr(e))

    threads = [threading.Thread(target=station, args=(t,)) for t in trajs]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    try:
        assert not errors, errors
        for t in trajs:
            _, pairs, *_ = sc.trajectory(t.trajectory_id)
            assert [p[0] for p in pairs] == list(range(len(t)))
            want = eng.score_vectors(eng.featurize_windows(windows(t.obs, 3), t.action))
            np.testing.assert_allclose([p[1] for p in pairs], want, atol=1e-6)
    finally:
        sc.close()


def test_page_tokens_name_any_id_the_server_stores():
    """A token held the id of the page's last entry and was capped at 4,096 characters: an id of ~3,000
    characters (or ~1,000 CJK ones) gave a next_page_token the server then refused as forged."""
    from qoq.indexer.scoring import rank_trajectories
    from qoq.server import paging

    ids = ["a" * 5000, "\u8def" * 3000, "b", "c"]
    ranking = rank_trajectories([(t, 0.5 - i / 10, 1) for i, t in enumerate(ids)], 2)
    seen, token = [], ""
    while True:
        page, token = paging.page(ranking, token, 1)
        seen += [t.trajectory_id for t in page]
        if not token:
            break
    assert seen == ids


def _wait_taken(scorer, timeout: float = 10.0) -> None:
    """Until the batcher has taken every queued pair (a fixed sleep flaked on a loaded machine)."""
    import time

    end = time.monotonic() + timeout
    while scorer._queue:
        assert time.monotonic() < end, "the batcher took nothing"
        time.sleep(0.01)
    time.sleep(0.05)


def test_a_pair_with_a_non_finite_gradient_fails_alone(artefacts, tmp_path):
    """A pair whose gradient is not finite gets INVALID_ARGUMENT (and its trajectory's later steps in the
    batch are dropped), while another station's pairs in the same micro-batch are scored -- they used to
    fail with the rogue pair's error. (Whether obs of 1e20 overflow depends on the trained weights: a
    LayerNorm can scale them back, and this test failed for such a policy; so those rows are made NaN.)"""
    import time

    import pytest

    from qoq.indexer.errors import InvalidInput
    from qoq.server.core import Aborted, LiveScorer

    eng = Engine.load(artefacts.index)
    real = eng.featurize_windows

    def overflowing(w, a):
        v = real(w, a)
        v[np.abs(w).reshape(len(w), -1).max(1) > 1e19] = np.nan  # as an overflowing gradient comes out
        return v
    eng.featurize_windows = overflowing
    sc = LiveScorer(eng, str(tmp_path / "store"))
    t = artefacts.trajectories[0]
    big = np.full_like(t.obs[0], 1e20)
    try:
        sc.featurize_lock.acquire()  # hold the batcher on a first micro-batch so the next one holds all of these
        first = sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])
        _wait_taken(sc)
        good = sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(1, 4)])
        rogue = sc.submit([("rogue", 0, big, t.action[0]), ("rogue", 1, t.obs[1], t.action[1])])
        sc.featurize_lock.release()
        [f.result(30) for f in first + good]
        with pytest.raises(InvalidInput, match=r"rogue step 0: its gradient is not finite \(obs/action values too large"):
            rogue[0].result(30)
        with pytest.raises(Aborted):
            rogue[1].result(30)
        _, pairs, *_ = sc.trajectory(t.trajectory_id)
        want = eng.score_vectors(real(windows(t.obs[:4], 1), t.action[:4]))
        np.testing.assert_allclose([p[1] for p in pairs], want, atol=1e-6)
        assert sc.submit([("rogue", 0, t.obs[0], t.action[0])])[0].result(30).n_pairs == 1  # it may start over

        # behind good steps of its own trajectory: those are stored, and the trajectory resumes at the bad step
        u = artefacts.trajectories[1]
        sc.featurize_lock.acquire()
        first = sc.submit([("other", 0, t.obs[0], t.action[0])])
        _wait_taken(sc)
        futs = sc.submit([(u.trajectory_id, 0, u.obs[0], u.action[0]), (u.trajectory_id, 1, u.obs[1], u.action[1]),
                          (u.trajectory_id, 2, big, u.action[2]), (u.trajectory_id, 3, u.obs[3], u.action[3])])
        sc.featurize_lock.release()
        first[0].result(30)
        assert [f.result(30).n_pairs for f in futs[:2]] == [1, 2]
        with pytest.raises(InvalidInput):
            futs[2].result(30)
        with pytest.raises(Aborted):
            futs[3].result(30)
        assert sc.submit([(u.trajectory_id, 1, u.obs[1], u.action[1])])[0].result(30).duplicate
        assert sc.submit([(u.trajectory_id, 2, u.obs[2], u.action[2])])[0].result(30).n_pairs == 3
    finally:
        if sc.featurize_lock.locked():
            sc.featurize_lock.release()
        sc.close()


def test_add_validation_from_a_trajectory_with_nothing_stored_yet_is_refused(artefacts, tmp_path):
    """Its pairs queued, none stored: it joined the set with no vectors (counted in the set weights:
    every score became inf / NaN, and it could not be removed)."""
    import pytest

    from qoq.indexer.errors import InvalidInput, NotFound
    from qoq.server.core import LiveScorer

    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    t = artefacts.trajectories[0]
    try:
        sc.featurize_lock.acquire()
        futs = sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(3)])
        with pytest.raises(NotFound, match="no stored pairs yet"):
            sc.add_validation("negative", stored_id=t.trajectory_id)
        sc.featurize_lock.release()
        [f.result(30) for f in futs]
        assert sc.engine.index.n_trajectories("negative") == 0
        assert sc.add_validation("negative", stored_id=t.trajectory_id)[1] == 3
        with pytest.raises(InvalidInput, match="has no vectors"):
            sc.engine.index.add(np.zeros((0, sc.engine.featurizer.dim), np.float32), "empty")
    finally:
        if sc.featurize_lock.locked():
            sc.featurize_lock.release()
        sc.close()


@pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])
def test_replies_past_the_message_limit_are_refused_naming_a_page_that_fits(artefacts, tmp_path, aio):
    """A trajectory's pairs, a ranking or a RerankArchive result too large for one message: grpc failed
    the call RESOURCE_EXHAUSTED ("Sent message larger than max"), which clients retry -- in vain. Now
    INVALID_ARGUMENT naming the page size (top_n) that fits, and the pairs page by step."""
    import grpc

    s = InProcess(artefacts.index, tmp_path / "store", max_message_bytes=4096, aio=aio,
                  archive_roots=(str(artefacts.root),), client_kw={"max_message_bytes": 8 << 20})
    try:
        c, t = s.client, artefacts.trajectories[0]
        steps = 300
        obs, act = np.resize(t.obs, (steps, t.obs.shape[1])), np.resize(t.action, (steps, t.action.shape[1]))
        for lo in range(0, steps, 20):
            c.score_pairs([("long", i, obs[i], act[i]) for i in range(lo, lo + 20)])
        for i in range(200):
            c.score_pairs([(f"short_{i:03d}", 0, obs[i], act[i])])
        for call, knob in ((lambda: c.get_trajectory("long", include_pairs=True), "page_size"),
                           (lambda: c.list_trajectories(), "page_size")):
            with pytest.raises(grpc.RpcError) as e:
                call()
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and f"pass {knob}" in e.value.details()
        want = s.scorer.trajectory("long")[1]
        pairs = c.stored_pairs("long", page_size=70)
        assert [(p.step, p.score, p.pos_max) for p in pairs] == [w[:3] for w in want] and len(pairs) == steps
        first = c.get_trajectory("long", include_pairs=True, page_size=70)
        assert [p.step for p in first.pairs] == list(range(70)) and first.next_page_token
        version = first.next_page_token.split(".")[1]  # (s2.<version of the stored maxes>.<step>)
        last = c.get_trajectory("long", include_pairs=True, page_size=70, page_token=f"s2.{version}.{steps - 11}")
        assert [p.step for p in last.pairs] == list(range(steps - 10, steps)) and not last.next_page_token
        for bad in ("x", "s2.-1", "s2.", "c2.abc", "s2.\u00b2", f"s2.{version}.-1", f"s2.{version}", "s2.x.1",
                    f"s2.{version}.\u00b2", f"s2.{version}.1.2"):
            with pytest.raises(grpc.RpcError) as e:
                c.get_trajectory("long", include_pairs=True, page_token=bad)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert len(c.ranking(page_size=50)) == 201
        import subprocess
        import sys

        top = subprocess.run([sys.executable, "-m", "qoq.cli", "top", "--server", s.addr, "-n", "0"],
                             capture_output=True, text=True, timeout=60)  # (the whole ranking: it pages)
        assert top.returncode == 0 and "201 trajectories" in top.stdout, top.stderr
        assert len([ln for ln in top.stdout.splitlines() if "short_" in ln]) == 200
        assert not c.get_trajectory("long").pairs  # without include_pairs: no pairs, no refusal
    finally:
        s.close()
    s = InProcess(artefacts.index, tmp_path / "store2", max_message_bytes=400, aio=aio,
                  archive_roots=(str(artefacts.root),))
    try:
        progress = []
        with pytest.raises(grpc.RpcError) as e:
            s.client.rerank(str(artefacts.archive), on_progress=progress.append)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "pass top_n" in e.value.details()
        assert not progress  # refused before any scoring
        res = s.client.rerank(str(artefacts.archive), top_n=3)
        assert len(res.ranking) == 3 and res.n_trajectories == len(artefacts.trajectories)
    finally:
        s.close()


def test_the_cached_ranking_follows_every_change_that_moves_it(artefacts, tmp_path):
    """ListTrajectories ranked every stored trajectory again for each page (0.3 s a page at 50k trajectories, a
    whole ranking read page by page 27 s: a review); one ranking now serves the pages of one state. Every change
    a ranking shows -- new pairs, a finish, a discard, a validation change -- must be seen at the next call."""
    from qoq.indexer.engine import Engine
    from qoq.server.core import LiveScorer

    scorer = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"))
    try:
        def ranked(finished_only=False):
            r, budget, finished, version = scorer.ranking(finished_only)
            return [(t.trajectory_id, round(t.score, 6), t.n_pairs, t.rank) for t in r], finished, version

        def send(tid, t, steps):
            for f in scorer.submit([(tid, s, t.obs[s], t.action[s]) for s in steps]):
                f.result(30)

        a, b = artefacts.trajectories[:2]
        send("a", a, range(3))
        send("b", b, range(2))
        first = ranked()
        assert ranked() == first and scorer.ranking()[0] is scorer.ranking()[0]  # (one ranking per state)
        send("b", b, range(2, 4))
        assert [x[2] for x in sorted(ranked()[0])] == [3, 4]
        scorer.finish("a")
        assert ranked()[1] == {"a"} and [x[0] for x in ranked(True)[0]] == ["a"]
        before = ranked()
        scorer.add_validation("negative", artefacts.negative[0])
        after = ranked()
        assert after[2] != before[2] and [x[1] for x in after[0]] != [x[1] for x in before[0]]
        scorer.discard("b")
        assert [x[0] for x in ranked()[0]] == ["a"]
    finally:
        scorer.close()
