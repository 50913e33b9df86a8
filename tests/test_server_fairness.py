"""One station flooding the scoring queue neither delays nor locks out the stations beside it."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from qoq.indexer.engine import Engine
from qoq.indexer.history import windows
from qoq.server.core import LiveScorer
from qoq.server.exceptions import QueueFull
from qoq.server.fairqueue import FairQueue
from server_fixtures import artefacts  # noqa: F401


def test_batches_are_taken_round_robin_in_step_order():
    q: FairQueue[tuple[str, int]] = FairQueue()
    for i in range(6):
        q.append("flood", ("flood", i))
    q.append("a", ("a", 0))
    q.append("a", ("a", 1))
    q.append("b", ("b", 0))
    assert (len(q), q.held("flood"), q.held("a"), q.held("c")) == (9, 6, 2, 0)
    assert q.take(4) == [("flood", 0), ("a", 0), ("b", 0), ("flood", 1)]
    q.append("c", ("c", 0))  # a newcomer waits for its turn behind those already waiting, not behind the flood
    assert q.take(4) == [("a", 1), ("flood", 2), ("c", 0), ("flood", 3)]
    assert q.take(10) == [("flood", 4), ("flood", 5)] and len(q) == 0 and q.take(3) == []


def test_a_trajectory_may_hold_no_more_than_the_room_left():
    q: FairQueue[int] = FairQueue()
    assert q.refusal({"f": 50}, 100) is None and q.refusal({"f": 51}, 100) is not None
    assert FairQueue.never_fits({"f": 51}, 100) and FairQueue.never_fits({"f": 1, "g": 100}, 100)
    assert not FairQueue.never_fits({"f": 40, "g": 20}, 100)
    assert not FairQueue.never_fits({f"s{i}": 1 for i in range(100)}, 100)
    for i in range(50):
        q.append("f", i)
    assert "trajectory f would hold 51" in q.refusal({"f": 1}, 100)
    for i in range(49):  # stations with one pair each fill the rest
        assert q.refusal({f"s{i}": 1}, 100) is None
        q.append(f"s{i}", i)
    assert q.refusal({"s0": 1}, 100) is not None and q.refusal({"new": 1}, 100) is None
    q.append("new", 0)
    assert q.refusal({"new2": 1}, 100).startswith("scoring queue full (100/100")


def test_a_batch_takes_at_most_per_key_of_one_trajectory_keeping_turns():
    q: FairQueue[str] = FairQueue()
    for i in range(10):
        q.append("f", f"f{i}")
        q.append("b", f"b{i}")
    q.append("a", "a0")
    assert q.take(10, per_key=2) == ["f0", "b0", "a0", "f1", "b1"] and q.n_keys == 2 and q.last_keys == 3
    assert q.take(3) == ["f2", "b2", "f3"] and len(q) == 13 and q.last_keys == 2
    assert q.take(1) == ["b3"] and q.last_keys == 1


@pytest.fixture(params=[16])
def held_scorer(artefacts, tmp_path, request):
    """A scorer (``max_batch`` the param) whose batcher is held on a first micro-batch until the test lets it go."""
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"), max_queue=256, max_batch=request.param)
    t = artefacts.trajectories[0]
    sc.featurize_lock.acquire()
    first = sc.submit([("first", 0, t.obs[0], t.action[0])])
    while len(sc._queue):  # (taken: the batcher waits for the featurizer)
        threading.Event().wait(0.01)
    try:
        yield sc, t
    finally:
        if sc.featurize_lock.locked():
            sc.featurize_lock.release()
        first[0].result(30)
        sc.close()


def test_a_stations_pair_waits_behind_one_micro_batch_not_a_flood(held_scorer):
    """A pair sent while another stream had 120 pairs queued came back after all of them (one FIFO)."""
    sc, t = held_scorer
    order: list[str] = []
    lock = threading.Lock()

    def note(tag):
        def done(_f):
            with lock:
                order.append(tag)
        return done
    obs, act = np.resize(t.obs, (120, t.obs.shape[1])), np.resize(t.action, (120, t.action.shape[1]))
    flood = sc.submit([("flood", i, obs[i], act[i]) for i in range(120)])
    station = sc.submit([("station", 0, t.obs[0], t.action[0]), ("station", 1, t.obs[1], t.action[1])])
    for i, f in enumerate(flood):
        f.add_done_callback(note(f"flood{i}"))
    for i, f in enumerate(station):
        f.add_done_callback(note(f"station{i}"))
    sc.featurize_lock.release()
    assert [f.result(60).n_pairs for f in flood] == list(range(1, 121))
    assert [f.result(60).n_pairs for f in station] == [1, 2]
    # batches of 16 alternate the two streams: the station's two pairs are in the first batch
    assert order.index("station1") < 16, order[:20]
    _, pairs, *_ = sc.trajectory("flood")
    want = sc.engine.score_vectors(sc.engine.featurize_windows(windows(obs, sc.engine.history), act))
    np.testing.assert_allclose([p[1] for p in pairs], want, atol=1e-6)  # (interleaved, each in step order)


def test_a_flood_is_refused_before_the_stations_beside_it(held_scorer):
    """With one FIFO a stream that had filled the queue got the stations beside it refused as 'queue full'."""
    sc, t = held_scorer
    o, a = t.obs[0], t.action[0]
    step = 0
    while True:  # flat out, as a station pipelining a whole archive
        try:
            sc.submit([("flood", step, o, a)])
        except QueueFull as e:
            assert "trajectory flood would hold 129 of the 129 queued pairs" in str(e)
            break
        step += 1
    assert step == 128
    for k in range(64):
        sc.submit([(f"station{k}", 0, o, a)])  # each station is still taken
    with pytest.raises(QueueFull):
        sc.submit([("flood", step, o, a)])


@pytest.mark.parametrize("held_scorer", [64], indirect=True)
def test_batches_stay_short_while_other_streams_are_about(held_scorer, monkeypatch):
    """Beside a 20 Hz station a flood's full micro-batches made the station's next pair, arriving while one was
    featurized, wait for all of it: one trajectory takes a quarter of max_batch while others are about."""
    from qoq.server import batcher

    monkeypatch.setattr(batcher, "SHARED_SECONDS", 600.0)  # (a loaded machine takes its time between batches)
    sc, t = held_scorer
    obs, act = np.resize(t.obs, (240, t.obs.shape[1])), np.resize(t.action, (240, t.action.shape[1]))
    alone = sc.submit([("alone", i, obs[i], act[i]) for i in range(120)])  # behind "first", alone: full batches
    sc.featurize_lock.release()
    [f.result(60) for f in alone]
    assert sc.batch_sizes == {1: 1, 64: 1, 56: 1}, sc.batch_sizes
    sc.featurize_lock.acquire()
    held = sc.submit([("held", 0, obs[0], act[0])])
    while len(sc._queue):
        threading.Event().wait(0.01)
    flood = sc.submit([("flood", i, obs[i], act[i]) for i in range(120)])
    station = sc.submit([("station", 0, t.obs[0], t.action[0])])
    sc.featurize_lock.release()
    assert [f.result(60).n_pairs for f in held + flood + station] == [1, *range(1, 121), 1]
    sizes = {k: v for k, v in sc.batch_sizes.items()}
    for k, v in {1: 1, 64: 1, 56: 1}.items():  # (the batches before)
        sizes[k] -= v
    sizes = {k: v for k, v in sizes.items() if v}
    # the held pair alone, then 16 of the flood beside the station, then the flood 16 at a time (the station
    # was batched beside it under a second ago)
    assert sizes == {1: 1, 17: 1, 16: 6, 8: 1}, sizes


def test_a_replay_refused_after_progress_starts_its_backoff_over(artefacts, tmp_path, monkeypatch):
    """A --window over half the server's queue is refused again and again, each time after some of it was stored;
    each refusal doubled the next wait (to 2 s each): 12x slower (the review). The refusals are injected, every
    10th answer, so that the test does not hang on how fast this machine featurizes (it did: a CI run on a
    faster clone saw one refusal, not the 3 the earlier timing-made version counted on)."""
    import grpc

    from qoq.client import replay as replay_mod
    from server_fixtures import InProcess

    waits: list[float] = []

    class Recorded:
        give_up_after = 60.0

        def delays(self):
            d = 0.002
            while True:
                waits.append(d)
                yield d
                d *= 2

    class Refused(grpc.RpcError):
        def code(self) -> grpc.StatusCode:
            return grpc.StatusCode.RESOURCE_EXHAUSTED

        def details(self) -> str:
            return "the scoring queue is full"

    answers = [0]

    class Refusing:  # a stream that is refused at every 10th answer, after the pair was sent (and is stored)
        def __init__(self, stream) -> None:
            self.stream = stream

        def __getattr__(self, name: str):
            return getattr(self.stream, name)

        def receive(self):
            answers[0] += 1
            if answers[0] % 10 == 0:
                raise Refused()
            return self.stream.receive()

    class Client:
        def __init__(self, client) -> None:
            self.client = client

        def open(self, *a, **kw):
            return Refusing(self.client.open(*a, **kw))

    monkeypatch.setattr(replay_mod, "BACK_PRESSURE", Recorded())
    s = InProcess(artefacts.index, tmp_path / "store")
    t = artefacts.trajectories[0]
    obs, act = np.resize(t.obs, (80, t.obs.shape[1])), np.resize(t.action, (80, t.action.shape[1]))
    try:
        res = replay_mod.replay(Client(s.client), [("w", obs, act)], stations=1, hz=0, window=7)
        assert res.finished == 1 and not res.errors, res.errors
        assert s.client.get_trajectory("w").trajectory.n_pairs == 80
        assert len(waits) >= 7 and max(waits) == 0.002, waits  # (each wait after progress starts over)
    finally:
        s.close()
