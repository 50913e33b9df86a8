"""Paged reads across a validation change: pages of two validation states are never mixed. The server
refuses a page token cut from replaced scores (ABORTED), and the clients page again from the first page."""
from __future__ import annotations

import asyncio

import grpc
import pytest

from qoq.client import aio
from qoq.client.api import REPAGE
from server_fixtures import InProcess, artefacts, server  # noqa: F401

S = grpc.StatusCode


def _stream_all(client, trajs) -> None:
    for t in trajs:
        s = client.open(t.trajectory_id)
        for o, a in zip(t.obs, t.action):
            s.send(o, a)
        s.finish()


def _toggle(client, tid: str):
    """A validation change each call: the stored trajectory ``tid`` in, then out, of the positive set (its
    own pairs' maxes become 1, then what they were)."""
    state = {"in": False}

    def change() -> None:
        if state["in"]:
            client.remove_validation("extra")
        else:
            client.add_validation(tid, stored=True, validation_id="extra")
        state["in"] = not state["in"]
    return change


def _pairs(r) -> list:
    return [(p.step, p.score, p.pos_max, p.neg_max) for p in r.pairs]


def _entries(rs) -> list:
    return [(e.trajectory_id, e.score, e.rank, e.in_budget) for e in rs]


def test_a_page_token_from_before_a_validation_change_is_aborted(server, artefacts):
    c, trajs = server.client, artefacts.trajectories[:5]
    _stream_all(c, trajs)
    tid = trajs[0].trajectory_id
    listed, pairs = c.list_trajectories(page_size=2), c.get_trajectory(tid, True, page_size=4)
    unchanged = c.list_trajectories(page_size=2, page_token=listed.next_page_token)  # (no change: a page follows)
    assert unchanged.trajectories and pairs.next_page_token
    before = _pairs(c.get_trajectory(tid, True))
    c.add_validation(tid, stored=True, validation_id="extra")  # (its own pairs: each pair's max becomes 1)
    for call in (lambda: c.list_trajectories(page_size=2, page_token=listed.next_page_token),
                 lambda: c.get_trajectory(tid, True, page_size=4, page_token=pairs.next_page_token)):
        with pytest.raises(grpc.RpcError) as e:
            call()
        assert e.value.code() == S.ABORTED and "page again from the first page" in e.value.details()
    # a first page after the change pages on; the scores moved (stale pages would have mixed the two)
    now = c.get_trajectory(tid, True, page_size=4)
    assert _pairs(c.get_trajectory(tid, True, page_size=4, page_token=now.next_page_token))
    assert _pairs(c.get_trajectory(tid, True)) != before
    assert c.info().n_stored_pairs == sum(len(t) for t in trajs)  # still serving


def test_the_clients_page_again_after_a_validation_change_cut_a_read(server, artefacts):
    c, trajs = server.client, artefacts.trajectories[:5]
    _stream_all(c, trajs)
    tid = trajs[0].trajectory_id
    change = _toggle(c, tid)
    for name, read in (("list_trajectories", lambda: c.ranking(page_size=2)),
                       ("get_trajectory", lambda: c.stored_pairs(tid, page_size=4))):
        real, firsts = getattr(c, name), []

        def spy(*a, **kw):
            r = real(*a, **kw)
            token = a[3] if name == "get_trajectory" else a[2]
            if not token:
                firsts.append(1)
                if len(firsts) == 1:
                    change()  # between the first page and the second
            return r

        setattr(c, name, spy)
        try:
            got = read()
        finally:
            delattr(c, name)
        assert len(firsts) == 2  # it started again, once
        if name == "list_trajectories":
            assert _entries(got) == _entries(c.list_trajectories().trajectories)  # all of the state after the change
        else:
            assert [(p.step, p.score, p.pos_max, p.neg_max) for p in got] == _pairs(c.get_trajectory(tid, True))


def test_a_read_cut_by_a_change_every_time_gives_up_with_aborted(server, artefacts):
    c, trajs = server.client, artefacts.trajectories[:5]
    _stream_all(c, trajs)
    change, real, firsts = _toggle(c, trajs[1].trajectory_id), c.list_trajectories, []

    def spy(*a, **kw):
        r = real(*a, **kw)
        if not a[2]:
            firsts.append(1)
            change()
        return r

    c.list_trajectories = spy
    with pytest.raises(grpc.RpcError) as e:
        c.ranking(page_size=2)
    assert e.value.code() == S.ABORTED and len(firsts) == REPAGE + 1


def test_a_page_token_survives_a_restart_without_a_validation_change(artefacts, tmp_path):
    store = tmp_path / "store"
    s = InProcess(artefacts.index, store)
    try:
        _stream_all(s.client, artefacts.trajectories[:5])
        first = s.client.list_trajectories(page_size=2)
        want = _entries(s.client.list_trajectories(page_size=2, page_token=first.next_page_token).trajectories)
    finally:
        s.close()
    s = InProcess(artefacts.index, store)
    try:
        assert _entries(s.client.list_trajectories(page_size=2, page_token=first.next_page_token).trajectories) == want
        s.client.add_validation(artefacts.trajectories[1].trajectory_id, stored=True, validation_id="extra")
    finally:
        s.close()
    s = InProcess(artefacts.index, store)  # the change was kept, and so was its version
    try:
        with pytest.raises(grpc.RpcError) as e:
            s.client.list_trajectories(page_size=2, page_token=first.next_page_token)
        assert e.value.code() == S.ABORTED
    finally:
        s.close()


def test_the_asyncio_client_pages_again_after_a_validation_change(server, artefacts):
    trajs = artefacts.trajectories[:5]
    _stream_all(server.client, trajs)
    tid = trajs[0].trajectory_id
    change = _toggle(server.client, tid)

    async def go():
        async with await aio.connect(server.addr) as c:
            real, firsts = c.get_trajectory, []

            async def spy(*a, **kw):
                r = await real(*a, **kw)
                if not a[3]:
                    firsts.append(1)
                    if len(firsts) == 1:
                        await asyncio.to_thread(change)
                return r

            c.get_trajectory = spy
            return await c.stored_pairs(tid, page_size=4), len(firsts)

    got, n_firsts = asyncio.run(asyncio.wait_for(go(), 120))
    assert n_firsts == 2
    assert [(p.step, p.score, p.pos_max, p.neg_max) for p in got] == _pairs(server.client.get_trajectory(tid, True))


def test_a_crash_inside_a_snapshot_and_a_scorer_out_of_service_give_versions_no_token_had(artefacts, tmp_path):
    """A crash after the index snapshot of a change but before the state's commit left the state at the old
    version: the restart recomputed every max against the new set and still accepted the old tokens. Out of
    service, the version was the store's + 1, which the store's next change after a restart reaches too."""
    from qoq.indexer.engine import Engine
    from qoq.server.core import LiveScorer

    store, t = tmp_path / "store", artefacts.trajectories[0]

    def scorer() -> LiveScorer:
        return LiveScorer(Engine.load(artefacts.index), str(store))

    sc = scorer()
    for f in sc.submit([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))]):
        f.result(30)
    sc.close()
    sc = scorer()
    v0, before = sc.ranking()[3], (store / "state.json").read_bytes()
    sc.add_validation("positive", stored_id=t.trajectory_id, validation_id="extra")
    assert sc.ranking()[3] == v0 + 1
    sc.close()
    (store / "state.json").write_bytes(before)  # as a crash after the index snapshot, before the commit
    sc = scorer()
    v = sc.ranking()[3]
    assert v > v0 + 1 and sc.engine.index.holds("extra", "positive")  # (the maxes were recomputed for it)
    assert sc.trajectory(t.trajectory_id)[1][0][2] == pytest.approx(1.0, abs=1e-5)  # its own pair: max 1
    sc.close()
    sc = scorer()
    assert sc.ranking()[3] == v  # the recovery's version was made durable
    sc.pairs.out_of_service("a snapshot failed (test)")
    from qoq.server.exceptions import Unavailable

    with pytest.raises(Unavailable, match="a snapshot failed"):  # (no ranking, so no token, out of service)
        sc.ranking()
    with sc.pairs.lock:
        broken = sc.pairs.version
    assert broken not in (v, v + 1)
    sc.close()
    sc = scorer()
    sc.remove_validation("positive", "extra")
    assert sc.ranking()[3] == v + 1 != broken
    sc.close()
