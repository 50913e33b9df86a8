"""What a client written from qoq.proto alone needs from the wire (found by writing one, another team's way): the
failed pair named in trailing metadata, the server's limits and validation ids in GetInfo, NOT_FOUND for an
archive that is not there, a malformed authorization entry said to be malformed."""
from __future__ import annotations

import math

import grpc
import pytest

from qoq.client import failed_pair
from qoq.proto import FAILED_STEP, FAILED_TRAJECTORY
from qoq.proto.qoq.v1 import qoq_pb2 as pb
from server_fixtures import InProcess, artefacts, server  # noqa: F401

OK = ([0.0] * 5, [0.0] * 2)
BOTH = pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])


def _error(fn, *a, **kw) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        fn(*a, **kw)
    return e.value


def test_an_error_about_one_pair_names_it_in_trailing_metadata(server):
    """The failing pair was only in the message's English ("trajectory q4 step 0: ..."): a client that wanted to
    send a ScorePairs call again without it had to parse that."""
    c = server.client
    e = _error(c.score_pairs, [("a", 0, *OK), ("b", 0, [0.0] * 4, OK[1])])  # b's obs has 4 values, not 5
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and failed_pair(e) == ("b", 0)
    md = dict(e.trailing_metadata())
    assert md[FAILED_TRAJECTORY] == b"b" and md[FAILED_STEP] == "0"  # (what any language's client reads)
    assert c.score_pairs([("a", 0, *OK)])[0].n_pairs == 1  # (the call was all-or-nothing: a was not stored)
    assert failed_pair(_error(c.score_pairs, [("a", 1, *OK), ("a", 3, *OK)])) == ("a", 3)  # out of order
    assert failed_pair(_error(c.score_pairs, [("tête-ü", 0, [math.nan] * 5, OK[1])])) == ("tête-ü", 0)
    assert failed_pair(_error(c.score_pairs, [("a", 0, [0.5] * 5, OK[1])])) == ("a", 0)  # stored with other values
    s = c.open("st")
    s.send(*OK)
    e = _error(s.send, OK[0], [math.inf, 0.0])  # a stream ends with its status: the pair is named there too
    assert e.code() == grpc.StatusCode.INVALID_ARGUMENT and failed_pair(e) == ("st", 1)
    c.finish("st")
    assert failed_pair(_error(c.score_pairs, [("st", 0, *OK), ("st", 1, *OK)])) == ("st", 1)  # finished
    # an error about no single pair names none
    assert failed_pair(_error(c.remove_validation, "nope")) is None
    assert failed_pair(_error(c.get_trajectory, "nope")) is None


@BOTH
def test_get_info_says_the_limits_and_the_validation_ids(artefacts, tmp_path, aio):
    """A client could not learn the message limit (it met it as RESOURCE_EXHAUSTED), the per-call and rate
    limits, nor which ids RemoveValidation takes (GetInfo gave counts alone)."""
    s = InProcess(artefacts.index, tmp_path / "store", max_message_bytes=8 << 20, max_pairs_per_call=32,
                  rate_limit=50.0, aio=aio)
    try:
        info = s.client.info()
        assert (info.max_message_bytes, info.max_pairs_per_call, info.rate_limit, info.rate_burst) == (8 << 20, 32, 50.0, 64.0)
        from qoq.indexer.index import ValidationIndex

        want = ValidationIndex.load(artefacts.index).trajectories("positive")
        assert list(info.positive_ids) == want and len(want) == info.n_positive_trajectories and not info.negative_ids
    finally:
        s.close()


def test_validation_ids_in_get_info_follow_adds_and_removes(server):
    c = server.client
    c.score_pairs([("t", i, [0.1 * i] * 5, OK[1]) for i in range(3)])
    c.stub.AddValidation(pb.AddValidationRequest(set=pb.NEGATIVE, stored_trajectory_id="t", validation_id="bad_t"))
    assert list(c.info().negative_ids) == ["bad_t"]
    first = c.info().positive_ids[0]
    c.remove_validation(first)
    info = c.info()
    assert first not in info.positive_ids and len(info.positive_ids) == info.n_positive_trajectories
    c.remove_validation("bad_t", which="negative")
    assert not c.info().negative_ids


def test_a_server_without_limits_reports_zeros(server):
    info = server.client.info()
    assert (info.max_pairs_per_call, info.rate_limit, info.rate_burst) == (0, 0.0, 0.0)
    assert info.max_message_bytes == 16 << 20


def test_an_archive_path_with_nothing_there_is_not_found(server):
    e = _error(server.client.rerank, "no_such_archive.zarr")
    assert e.code() == grpc.StatusCode.NOT_FOUND and "nothing there" in e.details()


@BOTH
def test_an_authorization_entry_without_bearer_is_said_to_be_malformed(artefacts, tmp_path, aio):
    (tmp_path / "tokens").write_text("station_a s3cret-a\n")
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tmp_path / "tokens"), client_token="s3cret-a",
                  aio=aio)
    try:
        call = s.client.channel.unary_unary("/qoq.v1.Scoring/GetInfo",
                                            request_serializer=pb.GetInfoRequest.SerializeToString,
                                            response_deserializer=pb.GetInfoResponse.FromString)
        e = _error(call, pb.GetInfoRequest(), metadata=(("authorization", "s3cret-a"),), timeout=10)
        assert e.code() == grpc.StatusCode.UNAUTHENTICATED and "malformed" in e.details()
        e = _error(call, pb.GetInfoRequest(), timeout=10)
        assert e.code() == grpc.StatusCode.UNAUTHENTICATED and "missing bearer token" in e.details()
        assert call(pb.GetInfoRequest(), metadata=(("authorization", "Bearer s3cret-a"),), timeout=10).obs_dim == 5
    finally:
        s.close()


def test_a_pair_whose_gradient_is_not_finite_and_the_steps_dropped_after_it_are_named(server):
    """Errors found after featurizing (the batcher's), not when the pair came in."""
    c = server.client
    e = _error(c.score_pairs, [("g", 0, *OK), ("g", 1, [3e38] * 5, OK[1]), ("g", 2, *OK)])
    assert "not finite" in e.details() and failed_pair(e) == ("g", 1)
    assert c.get_trajectory("g").trajectory.n_pairs == 1


def test_a_paged_ranking_lists_each_trajectory_once_though_scores_change_between_pages(server):
    """An open trajectory whose score fell between two pages was listed on both (the proto-alone client's
    walkthrough: 48 entries, 47 ids); the clients' ranking() keeps its first listing."""
    from qoq.client.messages import one_per_trajectory

    c = server.client
    for i, tid in enumerate("abcde"):
        c.score_pairs([(tid, 0, [0.2 * i] * 5, OK[1])])
    first = c.list_trajectories(page_size=2)
    top = first.trajectories[0].trajectory_id
    worst = c.list_trajectories().trajectories[-1]
    # the top trajectory's next pairs are the worst one's: its mean falls below the cursor, onto a later page
    stored = {"abcde"[i]: [0.2 * i] * 5 for i in range(5)}[worst.trajectory_id]
    c.score_pairs([(top, s, stored, OK[1]) for s in range(1, 40)])
    raw = first.trajectories[:]
    token = first.next_page_token
    while token:
        r = c.list_trajectories(page_size=2, page_token=token)
        raw += r.trajectories
        token = r.next_page_token
    assert [e.trajectory_id for e in raw].count(top) == 2  # (what the wire gives, as the proto now says)
    ids = [e.trajectory_id for e in one_per_trajectory(raw)]
    assert sorted(ids) == sorted("abcde")
    assert sorted(e.trajectory_id for e in c.ranking(page_size=2)) == sorted("abcde")


def test_a_validation_id_not_in_the_set_is_told_why_only_when_there_is_a_why(server):
    """Every NOT_FOUND of RemoveValidation carried the paragraph on calls that ended DEADLINE_EXCEEDED, a
    typo'd id's too; now it comes when an earlier call did remove it, and an id in the other set is said to be."""
    c = server.client
    e = _error(c.remove_validation, "nope")
    assert e.code() == grpc.StatusCode.NOT_FOUND and "DEADLINE_EXCEEDED" not in e.details()
    pos = list(c.info().positive_ids)
    e = _error(c.remove_validation, pos[0], which="negative")
    assert e.code() == grpc.StatusCode.NOT_FOUND and "(an entry of this id is in the positive set)" in e.details()
    c.remove_validation(pos[0])
    e = _error(c.remove_validation, pos[0])
    assert e.code() == grpc.StatusCode.NOT_FOUND and "an earlier call removed it" in e.details()
    # an id in both sets, removed from one: a retry is told first that an earlier call removed it
    c.score_pairs([("both", i, [0.1 * i] * 5, OK[1]) for i in range(3)])
    for which in (pb.POSITIVE, pb.NEGATIVE):
        c.stub.AddValidation(pb.AddValidationRequest(set=which, stored_trajectory_id="both"))
    c.remove_validation("both")
    d = _error(c.remove_validation, "both").details()
    assert d.index("an earlier call removed it") < d.index("(an entry of this id is in the negative set)")


@BOTH
def test_a_server_out_of_service_says_not_serving_to_health_checks(artefacts, tmp_path, aio):
    """Out of service (its store's lock file removed, here noticed by the fold thread before any call) the server
    answered every scoring call UNAVAILABLE while gRPC health said SERVING: no supervisor or load balancer could
    tell (the operations walkthrough)."""
    import time

    from grpc_health.v1 import health_pb2, health_pb2_grpc

    s = InProcess(artefacts.index, tmp_path / "store", aio=aio)
    try:
        health = health_pb2_grpc.HealthStub(s.client.channel)

        def status(service: str) -> int:
            return health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status

        assert status("") == status("qoq.v1.Scoring") == health_pb2.HealthCheckResponse.SERVING
        s.client.score_pairs([("t", 0, *OK)])
        (tmp_path / "store" / "lock").unlink()
        deadline = time.monotonic() + 20
        while status("qoq.v1.Scoring") != health_pb2.HealthCheckResponse.NOT_SERVING and time.monotonic() < deadline:
            time.sleep(0.1)
        assert status("qoq.v1.Scoring") == status("") == health_pb2.HealthCheckResponse.NOT_SERVING
        e = _error(s.client.score_pairs, [("t", 1, *OK)])
        assert e.code() == grpc.StatusCode.UNAVAILABLE and "removed or replaced" in e.details()
    finally:
        from qoq.server.exceptions import StoreGone

        with pytest.raises(StoreGone):  # (its last fold has nowhere to go: said at the stop, as before)
            s.close()


@BOTH
def test_get_info_says_what_a_dashboard_watches(artefacts, tmp_path, aio):
    """Nothing said the queue's depth, the streams open, the uptime, or that the server was out of service (it
    answered GetInfo as ever): the operations walkthrough."""
    import time

    s = InProcess(artefacts.index, tmp_path / "store", aio=aio)
    try:
        first = s.client.info()
        assert first.queued_pairs == 0 and first.open_streams == 0 and first.out_of_service == ""
        assert first.store_disk_free_bytes > 0
        with s.client.open("t") as stream:
            stream.send(*OK)
            assert s.client.info().open_streams == 1
        deadline = time.monotonic() + 10
        while s.client.info().open_streams and time.monotonic() < deadline:  # (the server ends its side after)
            time.sleep(0.05)
        later = s.client.info()
        assert later.open_streams == 0 and later.uptime_s > first.uptime_s > 0
        import threading

        def until(cond) -> None:
            end = time.monotonic() + 10
            while not cond() and time.monotonic() < end:
                time.sleep(0.02)
            assert cond()

        with s.scorer.featurize_lock:  # (the batcher waits to featurize: the pairs sent meanwhile stay queued)
            calls = [threading.Thread(target=s.client.score_pairs, args=([("q0", 0, *OK)],))]
            calls[0].start()  # its pair is taken into a micro-batch, which waits for the lock
            until(lambda: "q0" in s.scorer.pairs.trajs and s.scorer.queued == 0)
            calls += [threading.Thread(target=s.client.score_pairs, args=([(f"q{i}", 0, *OK)],)) for i in (1, 2)]
            for c in calls[1:]:
                c.start()
            until(lambda: s.client.info().queued_pairs == 2)
        for c in calls:
            c.join(10)
        assert s.client.info().queued_pairs == 0
        s.scorer.pairs.out_of_service("a test took it out of service")
        assert s.client.info().out_of_service == "a test took it out of service"
    finally:
        s.close()



@BOTH
def test_a_server_out_of_service_before_it_started_serving_says_so(artefacts, tmp_path, aio):
    """Out of service before start() hooked health in (its store lost while it opened), health said SERVING for
    ever (the review): the starting status is the scorer's."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from qoq.indexer.engine import Engine
    from qoq.server import app
    from qoq.server.core import LiveScorer

    scorer = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    scorer.pairs.out_of_service("lost while it opened")
    running = app.start(scorer, app.ServerConfig(insecure=True, aio=aio))
    try:
        ch = grpc.insecure_channel(f"127.0.0.1:{running.port}")
        got = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service="qoq.v1.Scoring"), timeout=10)
        assert got.status == health_pb2.HealthCheckResponse.NOT_SERVING
        ch.close()
    finally:
        running.stop(grace=0.5)
