"""Each bad input gets its status code, the server stays up; auth and TLS."""
from __future__ import annotations

import base64
import datetime
import math
import threading
import time

import grpc
import numpy as np
import pytest

from qoq.proto.qoq.v1 import qoq_pb2 as pb
from server_fixtures import InProcess, rpc_code as _code, artefacts, server  # noqa: F401


def test_bad_inputs_get_status_codes(server, artefacts):
    c = server.client
    ok = ([0.0] * 5, [0.0] * 2)
    S = grpc.StatusCode
    assert _code(c.score_pairs, [("t", 0, [0.0] * 4, ok[1])]) == S.INVALID_ARGUMENT  # wrong obs dim
    assert _code(c.score_pairs, [("t", 0, ok[0], [0.0] * 3)]) == S.INVALID_ARGUMENT  # wrong action dim
    assert _code(c.score_pairs, [("t", 0, [math.nan] + [0.0] * 4, ok[1])]) == S.INVALID_ARGUMENT
    assert _code(c.score_pairs, [("t", 0, ok[0], [math.inf, 0.0])]) == S.INVALID_ARGUMENT
    assert _code(c.score_pairs, [("", 0, *ok)]) == S.INVALID_ARGUMENT
    assert _code(c.score_pairs, [("t", 1, *ok)]) == S.INVALID_ARGUMENT  # out of order (step 0 first)
    c.score_pairs([("t", 0, *ok)])
    assert _code(c.score_pairs, [("t", 2, *ok)]) == S.INVALID_ARGUMENT
    # the same errors end a stream with the status; the trajectory goes on from a new stream
    s = c.open("t", start_step=5)
    with pytest.raises(grpc.RpcError) as e:
        s.send(*ok)
    assert e.value.code() == S.INVALID_ARGUMENT
    assert c.open("t", start_step=1).send(*ok).n_pairs == 2
    assert _code(c.get_trajectory, "nope") == S.NOT_FOUND
    assert _code(c.finish, "nope") == S.NOT_FOUND
    assert _code(c.remove_validation, "nope") == S.NOT_FOUND
    assert _code(c.list_trajectories, page_token="x") == S.INVALID_ARGUMENT
    assert _code(c.rerank, "no_such_archive.zarr") == S.NOT_FOUND  # under --archive-root, missing
    assert _code(c.rerank, "/no/such/archive.zarr") == S.PERMISSION_DENIED  # outside the roots
    assert _code(c.add_validation, "v", np.zeros((3, 4)), np.zeros((3, 2))) == S.INVALID_ARGUMENT
    # finished trajectories take no new steps
    c.finish("t")
    assert _code(c.score_pairs, [("t", 2, *ok)]) == S.INVALID_ARGUMENT
    assert c.score_pairs([("t", 1, *ok)])[0].duplicate
    # a stored step sent again with other values (a second station under the same id) is refused, not
    # answered as a duplicate (that station's demo was dropped without a word), on a stream too
    other = ([0.5] * 5, [0.0] * 2)
    with pytest.raises(grpc.RpcError) as e:
        c.score_pairs([("t", 0, *other)])
    assert e.value.code() == S.INVALID_ARGUMENT and "already stored with another obs/action" in e.value.details()
    assert _code(c.score_pairs, [("t", 1, ok[0], [0.0, 1e-7])]) == S.INVALID_ARGUMENT  # the action too
    with pytest.raises(grpc.RpcError) as e:
        c.open("t").send(*other)
    assert e.value.code() == S.INVALID_ARGUMENT
    assert c.get_trajectory("t").trajectory.n_pairs == 2 and c.score_pairs([("t", 0, *ok)])[0].duplicate
    # unknown fields (a newer client) are refused
    raw = pb.GetTrajectoryRequest(trajectory_id="t").SerializeToString() + b"\xa8\x06\x01"  # field 101 varint
    call = c.channel.unary_unary("/qoq.v1.Scoring/GetTrajectory", request_serializer=None,
                                 response_deserializer=pb.GetTrajectoryResponse.FromString)
    assert _code(call, raw) == S.INVALID_ARGUMENT
    # the server is still up
    assert c.info().n_trajectories == 1


def test_a_resend_with_other_values_adds_nothing_of_its_call_or_the_steps_pipelined_after_it(server):
    """A resend of a stored step with other obs/action (a second station under the same id, an id used again)
    was refused only at the commit: the steps a station pipelined after it were queued as new and stored
    behind the refusal -- one trajectory of two recordings (5 of 8 replayed demos mixed: a review)."""
    c = server.client
    rng = np.random.default_rng(0)
    a_obs, a_act = rng.normal(size=(3, 5)).tolist(), rng.normal(size=(3, 2)).tolist()
    b_obs, b_act = rng.normal(size=(8, 5)).tolist(), rng.normal(size=(8, 2)).tolist()
    with c.open("X") as st:
        for o, a in zip(a_obs, a_act):
            st.send(o, a)
    before = c.get_trajectory("X").trajectory
    st = c.open("X")  # recording B under the same id, 8 steps in flight before any score is read
    for o, a in zip(b_obs, b_act):
        st.send_async(o, a)
    with pytest.raises(grpc.RpcError) as e:
        for _ in range(8):
            st.receive()
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "step 0 is already stored" in e.value.details()
    time.sleep(0.3)  # (anything queued behind it would be stored by now)
    after = c.get_trajectory("X").trajectory
    assert (after.n_pairs, after.score) == (before.n_pairs, before.score) == (3, before.score)
    # ScorePairs is all-or-nothing: a mismatched resend refuses the new steps beside it
    assert _code(c.score_pairs, [("X", 2, b_obs[2], b_act[2]), ("X", 3, b_obs[3], b_act[3])]) == \
        grpc.StatusCode.INVALID_ARGUMENT
    assert c.get_trajectory("X").trajectory.n_pairs == 3
    # a step sent twice with other values in one call (neither stored yet): refused, nothing stored
    assert _code(c.score_pairs, [("Y", 0, a_obs[0], a_act[0]), ("Y", 0, b_obs[0], b_act[0])]) == \
        grpc.StatusCode.INVALID_ARGUMENT
    assert _code(c.get_trajectory, "Y") == grpc.StatusCode.NOT_FOUND
    # the same values again are duplicates, answered with what is stored, and the next step goes on
    res = c.score_pairs([("X", 2, a_obs[2], a_act[2]), ("X", 3, b_obs[3], b_act[3])])
    assert res[0].duplicate and not res[1].duplicate and res[1].n_pairs == 4


def test_a_resend_of_a_queued_step_is_checked_against_the_queued_values(artefacts, tmp_path):
    """A step still queued (not stored) sent again: the same values are its duplicate, other values refuse
    the call before anything of it is queued (checked in LiveScorer.submit, no server needed)."""
    from qoq.indexer.engine import Engine
    from qoq.indexer.errors import InvalidInput
    from qoq.server.core import LiveScorer

    scorer = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"))
    try:
        o, a = np.zeros(5, np.float32), np.zeros(2, np.float32)
        with scorer._qlock:  # (the batcher waits: step 0 stays queued)
            f0 = scorer.submit([("Q", 0, o, a)])
            with pytest.raises(InvalidInput, match="step 0 was already sent with another obs/action"):
                scorer.submit([("Q", 0, o + 1, a), ("Q", 1, o, a)])
            f1 = scorer.submit([("Q", 0, o, a), ("Q", 1, o, a)])
        assert [f.result(30).n_pairs for f in f0 + f1] == [1, 2, 2] and f1[0].result().duplicate
        assert scorer.pairs.trajs["Q"].pending == {}  # (stored: checked against the stored digests now)
    finally:
        scorer.close()


def test_empty_index_last_positive_and_deadline(server):
    c = server.client
    c.remove_validation("val_0")
    assert _code(c.remove_validation, "val_1") == grpc.StatusCode.FAILED_PRECONDITION  # last positive
    assert _code(c.score_pairs, [("t", 0, [0.0] * 5, [0.0] * 2)], timeout=1e-6) == grpc.StatusCode.DEADLINE_EXCEEDED
    assert c.score_pairs([("t", 0, [0.0] * 5, [0.0] * 2)])[0].n_pairs == 1


def test_empty_positive_set_is_failed_precondition(artefacts, tmp_path):
    from qoq.indexer.engine import Engine

    eng = Engine.load(artefacts.index)
    eng.index.remove("val_0")
    eng.index.remove("val_1")
    eng.save(tmp_path / "empty_index")
    s = InProcess(tmp_path / "empty_index", tmp_path / "store")
    try:
        assert _code(s.client.score_pairs, [("t", 0, [0.0] * 5, [0.0] * 2)]) == grpc.StatusCode.FAILED_PRECONDITION
        v = artefacts.validation[0]
        s.client.add_validation(v.trajectory_id, v.obs, v.action)
        assert s.client.score_pairs([("t", 0, [0.0] * 5, [0.0] * 2)])[0].n_pairs == 1
    finally:
        s.close()


def test_back_pressure(artefacts, tmp_path):
    """A full queue is RESOURCE_EXHAUSTED (retry later); a call larger than the whole queue, or with more
    pairs of one trajectory than half of it, is INVALID_ARGUMENT (it was refused as 'queue full' on an idle
    server, for ever). A trajectory holding more than the room left is refused before one with nothing queued."""
    import threading

    s = InProcess(artefacts.index, tmp_path / "store", max_queue=8)
    z = [0.0] * 5, [0.0] * 2

    def pairs(tid, steps):
        return [(tid, i, *z) for i in steps]
    try:
        for call in (pairs("t", range(5)), pairs("t", range(3)) + pairs("x", range(6))):
            with pytest.raises(grpc.RpcError) as e:
                s.client.score_pairs(call)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "split the call" in e.value.details()
        assert len(s.client.score_pairs(pairs("t", range(4)))) == 4
        release, busy, feat = threading.Event(), threading.Event(), s.scorer.engine.featurize_windows

        def held(w, a):  # the featurizer is busy: what is sent meanwhile waits in the queue
            busy.set()
            release.wait(30)
            return feat(w, a)
        s.scorer.engine.featurize_windows = held
        first = s.scorer.submit(pairs("u", [0]))  # taken by the batcher, held
        assert busy.wait(30)
        queued = s.scorer.submit(pairs("u", range(1, 5)))  # 4 of 8 queued: as many as the room left
        for tid, steps in (("u", [5]), ("v", range(3))):  # more than the room left: 3 + 4 of 8, 2 + 5 of 8
            with pytest.raises(grpc.RpcError) as e:
                s.client.score_pairs(pairs(tid, steps))
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "slow down" in e.value.details()
            assert f"trajectory {tid} would hold" in e.value.details()
        queued += s.scorer.submit(pairs("v", range(2))) + s.scorer.submit(pairs("w", [0]))  # 7 of 8
        with pytest.raises(grpc.RpcError) as e:
            s.client.score_pairs(pairs("x", range(2)))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "queue full (7/8" in e.value.details()
        release.set()
        assert [f.result(30).n_pairs for f in first + queued] == [1, 2, 3, 4, 5, 1, 2, 1]
        assert len(s.client.score_pairs(pairs("x", range(2)))) == 2
    finally:
        s.close()


def test_message_size_limit(artefacts, tmp_path):
    s = InProcess(artefacts.index, tmp_path / "store", max_message_bytes=1024)
    try:
        pairs = [("t", i, [0.0] * 5, [0.0] * 2) for i in range(100)]
        assert _code(s.client.score_pairs, pairs) == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert s.client.info().n_stored_pairs == 0
    finally:
        s.close()


def _self_signed(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(days=1))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]), critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    (tmp_path / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (tmp_path / "key.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                         serialization.NoEncryption()))
    return tmp_path / "cert.pem", tmp_path / "key.pem"


@pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])
def test_tls_and_tokens(artefacts, tmp_path, aio):
    pytest.importorskip("cryptography")
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from qoq.client import connect

    cert, key = _self_signed(tmp_path)
    (tmp_path / "tokens").write_text("# station token\nstation_a s3cret-a\nstation_b s3cret-b\n")
    tls = {"root_cert": cert, "server_name": "localhost"}
    s = InProcess(artefacts.index, tmp_path / "store", insecure=False, tls_cert=str(cert), tls_key=str(key),
                  tokens=str(tmp_path / "tokens"), client_token="s3cret-b", client_kw=tls, aio=aio)
    try:
        assert s.client.info().obs_dim == 5
        assert s.client.open("x").send([0.0] * 5, [0.0] * 2).n_pairs == 1
        for token in (None, "wrong"):
            c = connect(s.addr, token, **tls)
            assert _code(c.info) == grpc.StatusCode.UNAUTHENTICATED
            assert _code(lambda: c.open("y").send([0.0] * 5, [0.0] * 2)) == grpc.StatusCode.UNAUTHENTICATED
            h = health_pb2_grpc.HealthStub(c.channel).Check(health_pb2.HealthCheckRequest(service="qoq.v1.Scoring"))
            assert h.status == health_pb2.HealthCheckResponse.SERVING
            c.close()
        with pytest.raises(ConnectionError):  # plaintext to a TLS port never becomes ready
            connect(s.addr, "s3cret-a", wait_ready=1.0)
    finally:
        s.close()


def test_security_flags_are_checked():
    from qoq.indexer.errors import InvalidInput
    from qoq.server.app import ServerConfig, check_security

    with pytest.raises(InvalidInput):
        check_security(ServerConfig())  # no TLS, no --insecure
    with pytest.raises(InvalidInput):
        check_security(ServerConfig(tls_cert="c", tls_key="k"))  # TLS but no client auth
    check_security(ServerConfig(insecure=True))


def test_the_server_itself_gives_up_at_the_deadline(artefacts, tmp_path, monkeypatch):
    """With a featurizer slower than the caller's deadline, the server's handlers return at the
    deadline (they do not sit on the call until the batch is done) and the server keeps serving."""
    import threading
    import time

    from qoq.server import service

    ends: dict[str, float] = {}
    ended = {name: threading.Event() for name in ("ScorePairs", "FinishTrajectory")}

    def handler_end(name: str) -> float:
        # the client's own deadline can fire a moment before the handler's: wait for the handler
        assert ended[name].wait(6.0), f"{name} handler still running 6 s after the client's deadline"
        return ends[name]

    def timed(name):
        inner = getattr(service.ScoringServicer, name)

        def wrapper(self, request, context):
            try:
                r = inner(self, request, context)
                if hasattr(r, "__next__"):
                    r = list(r)
                return r
            finally:
                ends[name] = time.monotonic()
                ended[name].set()
        return wrapper

    monkeypatch.setattr(service.ScoringServicer, "ScorePairs", timed("ScorePairs"))
    monkeypatch.setattr(service.ScoringServicer, "FinishTrajectory", timed("FinishTrajectory"))
    s = InProcess(artefacts.index, tmp_path / "store")
    release = threading.Event()
    fast = s.scorer.engine.featurize_windows
    s.scorer.engine.featurize_windows = lambda w, a: (release.wait(10), fast(w, a))[1]
    try:
        t0 = time.monotonic()
        assert _code(s.client.score_pairs, [("slow", 0, [0.0] * 5, [0.0] * 2)], timeout=0.4) == grpc.StatusCode.DEADLINE_EXCEEDED
        # the handler returned at the deadline, the batch still blocked (10 s); 5 s: slack for a starved machine
        assert 0.3 < handler_end("ScorePairs") - t0 < 5.0
        t0 = time.monotonic()
        assert _code(s.client.stub.FinishTrajectory, pb.FinishTrajectoryRequest(trajectory_id="slow"),
                     timeout=0.4) == grpc.StatusCode.DEADLINE_EXCEEDED  # waits for its queued pair
        assert 0.3 < handler_end("FinishTrajectory") - t0 < 5.0
        release.set()
        r = s.client.score_pairs([("slow", 0, [0.0] * 5, [0.0] * 2)])[0]  # the timed-out pair was stored
        assert r.n_pairs == 1 and r.duplicate
        assert s.client.finish("slow").trajectory.n_pairs == 1
    finally:
        release.set()
        s.close()


def test_requests_that_do_not_parse_and_bad_page_tokens_are_invalid_argument(server, artefacts):
    """Raw bytes that are not a message: the thread-pool server answered INTERNAL, the aio server
    UNKNOWN (which clients retry); a negative page token returned the ranking's tail."""
    ch = server.client.channel
    raw = dict(request_serializer=lambda b: b, response_deserializer=lambda b: b)
    for bad in (b"\xff\xff\xff", pb.ScorePairsRequest(pairs=[pb.Pair(trajectory_id="x")]).SerializeToString()
                .replace(b"x", b"\xff")):  # a corrupt wire format; a string field of bad UTF-8
        with pytest.raises(grpc.RpcError) as e:
            ch.unary_unary("/qoq.v1.Scoring/ScorePairs", **raw)(bad, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "does not parse" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        list(ch.stream_stream("/qoq.v1.Scoring/ScoreStream", **raw)(iter([b"\xff\xff\xff"]), timeout=30))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "qoq.v1.Pair request does not parse" in e.value.details()
    t = artefacts.trajectories[0]
    server.client.score_pairs([(t.trajectory_id, 0, t.obs[0], t.action[0])])

    def c2(raw: bytes) -> str:
        return "c2." + base64.urlsafe_b64encode(raw).decode()

    forged = c2(b"[0, 1" + b"0" * 400 + b', "x"]')  # a score too big for a float
    deep = c2(b"[" * 1500)  # json's RecursionError was INTERNAL
    versions = [c2(v + b', 0.5, "x"]') for v in (b"[-1", b'["0"', b"[true", b"[0.0", b"[null")]
    # (int() of over 4,300 digits raised: was INTERNAL)
    for token in ("-1", " 1", "1_0", "9" * 5000, "c2.!!", forged, deep, *versions):
        assert _code(server.client.stub.ListTrajectories, pb.ListTrajectoriesRequest(page_token=token)) == \
            grpc.StatusCode.INVALID_ARGUMENT
    # tokens of the format before versions (a client paging across an upgrade): page again
    old = "c1." + base64.urlsafe_b64encode(b'[0.5, "x"]').decode()
    again = grpc.StatusCode.ABORTED
    assert _code(server.client.stub.ListTrajectories, pb.ListTrajectoriesRequest(page_token=old)) == again
    assert _code(server.client.stub.GetTrajectory, pb.GetTrajectoryRequest(
        trajectory_id=t.trajectory_id, include_pairs=True, page_token="s1.0")) == again
    assert server.client.info().n_stored_pairs == 1  # still serving


def test_rerank_of_an_archive_with_a_damaged_chunk_is_data_loss(server, artefacts, tmp_path):
    """A chunk that does not decode escaped as INTERNAL (a zstd RuntimeError)."""
    import shutil

    from qoq.client.archive import ArchiveError, read_demos

    bad = artefacts.root / "damaged.zarr"
    shutil.rmtree(bad, ignore_errors=True)
    shutil.copytree(artefacts.archive, bad)
    try:
        chunk = next(p for p in sorted((bad / "data" / "obs").rglob("*")) if p.is_file() and p.name != "zarr.json")
        chunk.write_bytes(b"garbage")
        assert _code(lambda: server.client.rerank("damaged.zarr")) == grpc.StatusCode.DATA_LOSS
        assert server.client.info().n_stored_pairs == 0  # still serving
        with pytest.raises(ArchiveError, match="cannot read data/obs"):
            read_demos(bad)
        shutil.rmtree(bad)
        shutil.copytree(artefacts.archive, bad)
        ids = next(p for p in sorted((bad / "meta" / "trajectory_id").rglob("*")) if p.is_file() and p.name != "zarr.json")
        ids.write_bytes(b"garbage")  # the ids' chunk too (was a zstd traceback in qoq stream)
        with pytest.raises(ArchiveError, match="cannot read"):
            read_demos(bad)
    finally:
        shutil.rmtree(bad, ignore_errors=True)


def test_validation_updates_whose_deadline_passes_change_nothing(artefacts, tmp_path):
    """AddValidation and RemoveValidation ignored their deadlines: held up behind the scorer's lock
    (a long micro-batch, another update), a call the client had given up on still changed the
    validation set when the lock came free."""
    from qoq.client.api import add_validation_request

    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        v = artefacts.validation[2]
        s.client.add_validation("extra", v.obs, v.action)
        before = s.client.info()
        held, release = threading.Event(), threading.Event()

        def hold():
            with s.scorer.pairs.lock:
                held.set()
                release.wait(10)
        th = threading.Thread(target=hold)
        th.start()
        assert held.wait(5)
        try:
            n = artefacts.negative[0]
            add = add_validation_request("neg", n.obs, n.action, "negative", False, "")
            assert _code(s.client.stub.AddValidation, add, timeout=0.3) == grpc.StatusCode.DEADLINE_EXCEEDED
            rm = pb.RemoveValidationRequest(set=pb.POSITIVE, validation_id="extra")
            assert _code(s.client.stub.RemoveValidation, rm, timeout=0.3) == grpc.StatusCode.DEADLINE_EXCEEDED
            time.sleep(0.5)  # the handlers ran past their deadlines, still waiting for the lock
        finally:
            release.set()
            th.join()
        time.sleep(0.5)
        after = s.client.info()
        assert (after.n_positive_trajectories, after.n_negative_trajectories) == \
            (before.n_positive_trajectories, before.n_negative_trajectories) == (3, 0)
        assert s.client.remove_validation("extra").n_positive_trajectories == 2  # and it still serves
    finally:
        s.close()


def test_a_validation_update_whose_deadline_passes_while_rescoring_says_so_on_retry(artefacts, tmp_path):
    """Once the set changed, the rescoring runs to its end: a deadline passing during it ended the call
    DEADLINE_EXCEEDED with the change made, and a retry was refused with no word of why (found by a review:
    4 of 10 deadlines between 10 and 50 ms on a tiny store)."""
    from qoq.client.api import add_validation_request

    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        replace = s.scorer.pairs.replace_maxes

        def slow(*a, **kw):  # a store large enough that rescoring outlasts the deadline
            time.sleep(1.5)
            return replace(*a, **kw)
        s.scorer.pairs.replace_maxes = slow
        featurize, calls = s.scorer.engine.featurize, []
        s.scorer.engine.featurize = lambda *a, **kw: (calls.append(1), featurize(*a, **kw))[1]
        v, n0 = artefacts.validation[2], s.client.info().n_positive_trajectories
        add = add_validation_request("extra", v.obs, v.action, "positive", False, "")
        assert _code(s.client.stub.AddValidation, add, timeout=1.0) == grpc.StatusCode.DEADLINE_EXCEEDED
        time.sleep(2.5)
        assert s.client.info().n_positive_trajectories == n0 + 1 and len(calls) == 1
        with pytest.raises(grpc.RpcError) as e:
            s.client.add_validation("extra", v.obs, v.action)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "ended DEADLINE_EXCEEDED" in e.value.details()
        assert len(calls) == 1  # refused before it was featurized
        rm = pb.RemoveValidationRequest(set=pb.POSITIVE, validation_id="extra")
        assert _code(s.client.stub.RemoveValidation, rm, timeout=0.5) == grpc.StatusCode.DEADLINE_EXCEEDED
        time.sleep(2.0)
        with pytest.raises(grpc.RpcError) as e:
            s.client.remove_validation("extra")
        assert e.value.code() == grpc.StatusCode.NOT_FOUND and "ended DEADLINE_EXCEEDED" in e.value.details()
        assert s.client.info().n_positive_trajectories == n0
    finally:
        s.close()


def test_two_adds_of_one_validation_id_at_once_the_second_is_told_why(artefacts, tmp_path):
    """Two retries of one add at once both passed the check before featurizing; the second then got the
    index's bare "already in the set", without the hint that an earlier call may have made the change."""
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        v, n0, errors = artefacts.validation[2], s.client.info().n_positive_trajectories, []

        def add():
            try:
                s.client.add_validation("extra", v.obs, v.action)
            except grpc.RpcError as e:
                errors.append(e)
        s.scorer.featurize_lock.acquire()  # both calls pass the first check and wait to featurize
        try:
            threads = [threading.Thread(target=add) for _ in range(2)]
            for th in threads:
                th.start()
            time.sleep(0.5)
        finally:
            s.scorer.featurize_lock.release()
        for th in threads:
            th.join(10)
        assert len(errors) == 1 and errors[0].code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "already in the positive validation set" in errors[0].details()
        assert "ended DEADLINE_EXCEEDED" in errors[0].details()
        assert s.client.info().n_positive_trajectories == n0 + 1
    finally:
        s.close()


def test_empty_ids_wrong_folders_and_negative_chunks_are_invalid_argument(server, artefacts):
    """An empty id was NOT_FOUND ("unknown trajectory ''") for FinishTrajectory, GetTrajectory and
    RemoveValidation while ScorePairs called it INVALID_ARGUMENT; RerankArchive of a folder that is
    no archive (the index folder) was DATA_LOSS, the code for a corrupt one; chunk_trajectories < 0
    was taken as 1 (found by a proto review)."""
    stub, bad = server.client.stub, grpc.StatusCode.INVALID_ARGUMENT
    assert _code(stub.FinishTrajectory, pb.FinishTrajectoryRequest()) == bad
    assert _code(stub.GetTrajectory, pb.GetTrajectoryRequest()) == bad
    assert _code(stub.RemoveValidation, pb.RemoveValidationRequest()) == bad
    assert _code(lambda: server.client.rerank("index")) == bad
    req = pb.RerankArchiveRequest(path=artefacts.archive.name, chunk_trajectories=-5)
    assert _code(lambda: list(stub.RerankArchive(req, timeout=30))) == bad
    assert server.client.rerank(artefacts.archive.name).n_trajectories == len(artefacts.trajectories)


def test_ids_too_long_or_with_control_characters_are_invalid_argument(server, artefacts):
    """A 20,000-character id was stored, and every later error naming it reached the client as
    RESOURCE_EXHAUSTED (its trailers over grpc's 16 KiB metadata limit), which stations retry, instead
    of INVALID_ARGUMENT or NOT_FOUND (found by a review)."""
    c, ok, bad = server.client, ([0.0] * 5, [0.0] * 2), grpc.StatusCode.INVALID_ARGUMENT
    long = "x" * 20_000
    with pytest.raises(grpc.RpcError) as e:
        c.score_pairs([(long, 0, *ok)])
    assert e.value.code() == bad and "at most 256" in e.value.details()
    with pytest.raises(grpc.RpcError) as e, c.open(long) as stream:
        stream.send(*ok)
    assert e.value.code() == bad
    for call in (c.get_trajectory, c.finish, c.discard, c.remove_validation):
        assert _code(call, long) == bad, call
    assert _code(c.add_validation, long, np.zeros((3, 5)), np.zeros((3, 2))) == bad
    for tid in ("a\x00b", "a\nb", "tab\there", "a\x85b", "a\u2028b", " ", "  \u3000"):  # (C1, line separator, blank)
        assert _code(c.score_pairs, [(tid, 0, *ok)]) == bad
    edge = "\u00e9" * 256  # the limit counts characters
    assert c.score_pairs([(edge, 0, *ok)])[0].n_pairs == 1 and c.get_trajectory(edge).trajectory.n_pairs == 1
    assert c.info().n_trajectories == 1  # nothing of the refused ids was stored
    # any other long message (here a path) is cut to fit the trailers, so the status is the error's own
    with pytest.raises(grpc.RpcError) as e:
        c.rerank("y" * 20_000 + ".zarr")
    assert e.value.code() == grpc.StatusCode.NOT_FOUND and "bytes cut" in e.value.details()
    # an id a store held before ids were checked can still be streamed to, fetched, finished and discarded
    import qoq.server.core as core

    check, core.check_id = core.check_id, lambda tid: None
    try:
        c.score_pairs([(long, 0, *ok)])
    finally:
        core.check_id = check
    assert c.score_pairs([(long, 1, *ok)])[0].n_pairs == 2 and c.get_trajectory(long).trajectory.n_pairs == 2
    assert c.finish(long).trajectory.n_pairs == 2 and c.discard(long) is not None


def test_finished_only_lists_the_finished_trajectories_with_their_ranks_among_all(server, artefacts):
    """finished_only re-ranked the finished trajectories among themselves and took the budget over
    them: a finished trajectory's rank and keep mark disagreed with its FinishTrajectory answer."""
    c = server.client
    trajs = artefacts.trajectories[:6]
    for t in trajs:
        s = c.open(t.trajectory_id)
        for o, a in zip(t.obs, t.action):
            s.send(o, a)
        s.close()
    answers = {t.trajectory_id: c.finish(t.trajectory_id).trajectory for t in trajs[1::2]}  # (nothing changes between)
    everyone = {e.trajectory_id: e for e in c.list_trajectories().trajectories}
    r = c.list_trajectories(finished_only=True)
    assert [e.trajectory_id for e in r.trajectories] == sorted(answers, key=lambda t: everyone[t].rank)
    assert r.total == 3 and r.budget == c.list_trajectories().budget == 3
    for e in r.trajectories:
        assert (e.rank, e.in_budget) == (everyone[e.trajectory_id].rank, everyone[e.trajectory_id].in_budget) == \
            (answers[e.trajectory_id].rank, answers[e.trajectory_id].in_budget) and e.finished


def _close_while_a_pair_is_queued(s: InProcess, t, tid: str, release: threading.Event, close) -> tuple:
    """Step 0 stored, step 1 queued behind a featurizer held until ``release``, then ``close(stub, tid)`` (a
    FinishTrajectory or DiscardTrajectory future) started and waiting for it: (step 1's future, close's)."""
    c = s.client
    fast = s.scorer.engine.featurize_windows
    c.score_pairs([(tid, 0, t.obs[0], t.action[0])])
    s.scorer.engine.featurize_windows = lambda w, a: (release.wait(10), fast(w, a))[1]
    # (kept in f1: a future that is collected cancels its call)
    f1 = c.stub.ScorePairs.future(pb.ScorePairsRequest(pairs=[pb.Pair(trajectory_id=tid, step=1, obs=t.obs[1],
                                                                 action=t.action[1])]))
    t0 = time.monotonic()
    while s.scorer.pairs.trajs[tid].next_step < 2 and time.monotonic() - t0 < 5:  # (the pair is queued)
        time.sleep(0.02)
    assert s.scorer.pairs.trajs[tid].next_step == 2, (f1.done(), f1.done() and f1.exception())
    closing = close(c.stub, tid)
    t0 = time.monotonic()
    while not s.scorer.pairs.trajs[tid].closing and time.monotonic() - t0 < 5:  # (it waits for the pair)
        time.sleep(0.02)
    return f1, closing


def test_a_trajectory_is_not_reported_finished_while_its_finish_waits(artefacts, tmp_path):
    """FinishTrajectory set the flag before waiting for the queued pairs: GetTrajectory and finished_only
    showed the trajectory finished meanwhile, and took it back when the finish timed out."""
    s = InProcess(artefacts.index, tmp_path / "store")
    release, c, t = threading.Event(), s.client, artefacts.trajectories[0]
    try:
        _, fin = _close_while_a_pair_is_queued(s, t, "slow", release, lambda stub, tid: stub.FinishTrajectory.future(
            pb.FinishTrajectoryRequest(trajectory_id=tid), timeout=10))
        assert not c.get_trajectory("slow").trajectory.finished
        assert [e.trajectory_id for e in c.list_trajectories(finished_only=True).trajectories] == []
        with pytest.raises(grpc.RpcError) as e:  # it takes no new steps meanwhile
            c.score_pairs([("slow", 2, t.obs[2], t.action[2])])
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "being finished" in e.value.details()
        release.set()
        assert fin.result().trajectory.finished and fin.result().trajectory.n_pairs == 2
        assert c.get_trajectory("slow").trajectory.finished
    finally:
        release.set()
        s.close()


def test_a_new_step_while_a_discard_waits_is_told_it_is_being_discarded(artefacts, tmp_path):
    """It was told 'being finished' (found by a review): the station's operator had discarded the take."""
    s = InProcess(artefacts.index, tmp_path / "store")
    release, c, t = threading.Event(), s.client, artefacts.trajectories[0]
    try:
        f1, dis = _close_while_a_pair_is_queued(s, t, "d", release, lambda stub, tid: stub.DiscardTrajectory.future(
            pb.DiscardTrajectoryRequest(trajectory_id=tid), timeout=10))
        with pytest.raises(grpc.RpcError) as e:
            c.score_pairs([("d", 2, t.obs[2], t.action[2])])
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "being discarded" in e.value.details()
        release.set()
        assert f1.result().scores[0].n_pairs == 2 and dis.result() is not None
        with pytest.raises(grpc.RpcError) as e:
            c.score_pairs([("d", 2, t.obs[2], t.action[2])])
        assert "was discarded" in e.value.details()
    finally:
        release.set()
        s.close()


def test_a_rerank_cancelled_by_its_client_ends_without_tracebacks(artefacts, tmp_path, caplog):
    """The aio server closed the job's generator while its ``next`` still ran in the pool ("generator
    already executing"), and grpc logged tracebacks for the status it could not send. The job's
    generator is closed after that ``next``; the server serves on."""
    import logging

    s = InProcess(artefacts.index, tmp_path / "store", archive_roots=(str(artefacts.root),), aio=True)
    try:
        with caplog.at_level(logging.WARNING):
            for k in range(4):
                call = s.client.stub.RerankArchive(pb.RerankArchiveRequest(path=str(artefacts.archive),
                                                                           chunk_trajectories=1))
                for _ in range(1 + k % 2):
                    next(call)
                call.cancel()
                time.sleep(0.5)  # (the chunk being scored ends, then the job is closed)
        bad = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert not bad, [r.getMessage() for r in bad]
        assert len(s.client.rerank(str(artefacts.archive)).ranking) == len(artefacts.trajectories)
    finally:
        s.close()


def test_finish_and_discard_waiting_side_by_side_leave_one_consistent_state(artefacts, tmp_path):
    """Each checked the trajectory once, before waiting for its queued pairs: a finish after a discard
    marked a discarded take finished and failed with StopIteration (INTERNAL), and a second discard
    succeeded. After the wait each checks again."""
    from concurrent.futures import ThreadPoolExecutor

    from qoq.indexer.errors import NotFound

    s = InProcess(artefacts.index, tmp_path / "store")
    sc, t = s.scorer, artefacts.trajectories[0]
    fast = sc.engine.featurize_windows
    try:
        for k, calls in enumerate([("discard", "discard"), ("finish", "discard"), ("discard", "finish")] * 2):
            tid, release = f"t{k}", threading.Event()
            sc.submit([(tid, 0, t.obs[0], t.action[0])])[0].result(10)
            sc.engine.featurize_windows = lambda w, a: (release.wait(10), fast(w, a))[1]
            sc.submit([(tid, 1, t.obs[1], t.action[1])])
            time.sleep(0.2)
            with ThreadPoolExecutor(2) as pool:
                futs = [pool.submit(getattr(sc, c), tid, 10) for c in calls]
                time.sleep(0.2)  # (both wait for the queued pair)
                release.set()
                outcome = []
                for c, f in zip(calls, futs):
                    try:
                        f.result()
                        outcome.append(c)
                    except NotFound:
                        outcome.append("not found")
            sc.engine.featurize_windows = fast
            assert outcome.count("discard") == 1, outcome  # exactly one discard took it
            assert sc.pairs.trajs[tid].discarded and tid not in [r.trajectory_id for r in sc.ranking()[0]]
            if "finish" in calls and "finish" in outcome:  # (finished before the discard: both stored)
                assert tid in sc.store.state.finished
            else:
                assert tid not in sc.store.state.finished
    finally:
        s.close()


def test_a_score_pairs_call_waits_one_deadline_not_one_per_pair(artefacts, tmp_path, monkeypatch):
    """Each pair's result waited the call's whole remaining time: 4 pairs in 4 micro-batches of 0.3 s each
    kept the handler past a 0.4 s deadline until the last was scored."""
    from qoq.server import service

    ended = threading.Event()
    inner = service.ScoringServicer.ScorePairs

    def timed(self, request, context):
        try:
            return inner(self, request, context)
        finally:
            ended.set()

    monkeypatch.setattr(service.ScoringServicer, "ScorePairs", timed)
    s = InProcess(artefacts.index, tmp_path / "store", max_batch=1)
    fast = s.scorer.engine.featurize_windows
    s.scorer.engine.featurize_windows = lambda w, a: (time.sleep(1.0), fast(w, a))[1]
    try:
        pairs = [("t", i, [0.1 * i] * 5, [0.0] * 2) for i in range(4)]
        t0 = time.monotonic()
        assert _code(s.client.score_pairs, pairs, timeout=0.4) == grpc.StatusCode.DEADLINE_EXCEEDED
        assert ended.wait(10.0) and time.monotonic() - t0 < 2.5  # (was 1 s short of the 4th pair's 4 s)
        # the call's pairs are queued all the same: a resend after the deadline gets them as duplicates
        assert s.client.finish("t").trajectory.n_pairs == 4
    finally:
        s.close()


def test_first_pairs_of_other_sizes_at_once_cannot_both_be_accepted(artefacts, tmp_path):
    """With no dims recorded (a policy without obs_dim), two first calls of other sizes both passed the check
    outside the queue lock; the second's pairs then failed the whole micro-batch (np.stack) as INTERNAL."""
    from qoq.indexer.errors import InvalidInput

    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        sc = s.scorer
        sc.obs_dim = sc.action_dim = None
        real = sc._check_pair
        sc._check_pair = lambda *a: None  # as if both calls had passed it before either took the lock
        try:
            sc.submit([("a", 0, [0.0] * 5, [0.0] * 2)])[0].result(5)
            with pytest.raises(InvalidInput, match="expected 5/2"):
                sc.submit([("b", 0, [0.0] * 4, [0.0] * 2)])
            with pytest.raises(InvalidInput, match="expected 5/2"):  # a call of mixed sizes, whole
                sc.submit([("c", 0, [0.0] * 5, [0.0] * 2), ("c", 1, [0.0] * 5, [0.0] * 3)])
        finally:
            sc._check_pair = real
        assert s.client.get_trajectory("a").trajectory.n_pairs == 1
    finally:
        s.close()


def test_a_failure_resolving_duplicates_fails_the_duplicates_alone(artefacts, tmp_path):
    """It rewound every trajectory of the micro-batch to what was stored, its just-stored pairs' included,
    while their later steps were queued: those were stored past the rewound counter, and the station's next
    step was then refused as 'out of order' for good."""
    import threading

    s = InProcess(artefacts.index, tmp_path / "store", max_batch=2)  # (step 2 in a micro-batch of its own)
    sc = s.scorer
    try:
        pair = lambda i: ("t", i, [0.1 * i] * 5, [0.0] * 2)  # noqa: E731
        sc.submit([pair(0)])[0].result(5)
        gate, real_stage = threading.Event(), sc._stage
        sc._stage = lambda items: (gate.wait(5), real_stage(items))[1]
        first = sc.submit([pair(0), pair(1)])  # a duplicate and a new step, one micro-batch
        later = sc.submit([pair(2)])
        real_resolve = sc.pairs.resolve_duplicates

        def resolve(items):
            if items:
                raise MemoryError("test")
            real_resolve(items)

        sc.pairs.resolve_duplicates = resolve
        gate.set()
        with pytest.raises(MemoryError):
            first[0].result(5)
        assert first[1].result(5).n_pairs == 2 and later[0].result(5).n_pairs == 3
        assert sc.submit([pair(3)])[0].result(5).n_pairs == 4  # the station goes on
    finally:
        s.close()


def test_a_validation_demo_of_other_dims_than_the_scored_pairs_is_invalid_argument(artefacts, tmp_path):
    """With dims recorded by the store alone (a policy that records none), AddValidation featurized a demo of
    other dims (INTERNAL at best); the first validation demo of such a server now sets them, as offline."""
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        s.scorer.engine.index.meta.pop("obs_dim"), s.scorer.engine.index.meta.pop("action_dim")
        s.scorer.obs_dim = s.scorer.action_dim = None
        v = artefacts.validation[2]
        s.client.add_validation("v", v.obs, v.action)
        assert (s.scorer.obs_dim, s.scorer.action_dim) == (5, 2) == (s.scorer.engine.index.meta["obs_dim"],
                                                                     s.scorer.engine.index.meta["action_dim"])
        assert _code(s.client.add_validation, "w", v.obs[:, :4], v.action) == grpc.StatusCode.INVALID_ARGUMENT
        assert _code(s.client.score_pairs, [("t", 0, [0.0] * 4, [0.0] * 2)]) == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        s.close()


def test_validation_demos_of_no_steps_or_the_wrong_rank_are_refused_with_what_is_wrong(server):
    """A demo of 0 steps was told '0 obs / 0 action values do not match n_steps=0' (they do); a 1-D obs
    failed inside the client with a bare IndexError (found by a review)."""
    req = pb.AddValidationRequest(trajectory=pb.TrajectoryData(trajectory_id="v", n_steps=0, obs_dim=5, action_dim=2))
    with pytest.raises(grpc.RpcError) as e:
        server.client.stub.AddValidation(req, timeout=10)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "at least 1, got 0, 5, 2" in e.value.details()
    with pytest.raises(ValueError, match=r"arrays \[T, D\] and \[T, A\] of one length T, got shapes \(5,\)"):
        server.client.add_validation("v", np.zeros(5), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="of one length"):
        server.client.add_validation("v", np.zeros((3, 5)), np.zeros((2, 2)))


@pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])
def test_open_streams_at_the_limit_leave_other_calls_served(artefacts, tmp_path, aio):
    """With --workers streams open, every other call (GetInfo, FinishTrajectory, ListTrajectories, the
    health check) was refused RESOURCE_EXHAUSTED "Concurrent RPC limit exceeded!". The streams have their
    own limit now, refused with a message naming it; other calls are served beside them."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    s = InProcess(artefacts.index, tmp_path / "store", max_workers=3, aio=aio)
    try:
        c = s.client
        c.score_pairs([("done", 0, [0.0] * 5, [0.0] * 2)])
        streams = [c.open(f"h{i}") for i in range(3)]
        for st in streams:
            assert st.send([0.0] * 5, [0.0] * 2).n_pairs == 1
        with pytest.raises(grpc.RpcError) as e:
            c.open("one_too_many").send([0.0] * 5, [0.0] * 2)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "--workers" in e.value.details()
        assert c.info().n_open_trajectories == 4
        assert c.finish("done").trajectory.n_pairs == 1 and len(c.ranking()) == 4
        health = health_pb2_grpc.HealthStub(c.channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
        streams[0].finish()
        assert c.open("next").send([0.0] * 5, [0.0] * 2).n_pairs == 1  # a slot freed
    finally:
        s.close()


def test_a_resend_is_checked_without_waiting_for_the_stored_pairs_lock(artefacts, tmp_path):
    """The aio server calls submit on its event loop: the first version of the resend check read the stored
    digests under the stored pairs' lock, so one station's resend during a validation update (or any commit)
    stalled every stream and health check for as long (2.6 s of a 3 s hold: the diff review)."""
    import threading

    from qoq.indexer.engine import Engine
    from qoq.indexer.errors import InvalidInput
    from qoq.server.core import LiveScorer

    scorer = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "s"))
    try:
        o, a = np.zeros(5, np.float32), np.zeros(2, np.float32)
        scorer.submit([("R", 0, o, a)])[0].result(30)
        held, release = threading.Event(), threading.Event()

        def hold():
            with scorer.pairs.lock:
                held.set()
                release.wait(10)

        th = threading.Thread(target=hold)
        th.start()
        try:
            assert held.wait(10)
            t0 = time.monotonic()
            futures = scorer.submit([("R", 0, o, a)])  # the same values: queued as a duplicate, at once
            with pytest.raises(InvalidInput, match="already stored with another"):
                scorer.submit([("R", 0, o + 1, a)])
            assert time.monotonic() - t0 < 1.0
        finally:
            release.set()
            th.join()
        assert futures[0].result(30).duplicate
    finally:
        scorer.close()


def test_rerank_archive_reads_nothing_outside_its_roots_bounds_its_chunks_and_names_the_archive(artefacts, tmp_path,
                                                                                                monkeypatch):
    """A review of the server's RerankArchive: an HDF5 file under --archive-root whose demos were external links
    (or virtual datasets) to a file outside it was read and scored (its ids came back); a request's
    chunk_trajectories alone sized a chunk, so one call held a whole archive's vectors (4.3 GB) and long
    episodes gave no progress; a wrong dim named no archive; a budget above the archive kept it all."""
    import h5py

    import qoq.server.admin as admin
    from qoq.indexer.errors import InvalidInput
    from qoq.indexer.storage import read_archive, write_hdf5, write_zarr
    from qoq.indexer.trajectory import Trajectory
    from server_fixtures import synth

    root, outside = tmp_path / "root", tmp_path / "outside"
    root.mkdir()
    outside.mkdir()
    secret = synth(3, seed=9, prefix="secret")
    write_hdf5(outside / "secret.hdf5", secret)
    with h5py.File(root / "extlink.hdf5", "w") as f:
        for t in secret:
            f[f"data/{t.trajectory_id}"] = h5py.ExternalLink(str(outside / "secret.hdf5"), f"/data/{t.trajectory_id}")
    with h5py.File(root / "vds.hdf5", "w") as f:
        for t in secret:
            for name, shape in (("obs/state", t.obs.shape), ("actions", t.action.shape)):
                layout = h5py.VirtualLayout(shape=shape, dtype="f4")
                layout[...] = h5py.VirtualSource(str(outside / "secret.hdf5"), f"data/{t.trajectory_id}/{name}", shape=shape)
                f.create_virtual_dataset(f"data/{t.trajectory_id}/{name}", layout)
    write_hdf5(root / "ok.hdf5", artefacts.trajectories)
    rng = np.random.default_rng(0)
    write_zarr(root / "wide.zarr", [Trajectory(f"w{i}", rng.normal(size=(10, 7)), rng.normal(size=(10, 2)))
                                    for i in range(2)])
    write_zarr(root / "long.zarr", synth(2, t=600))
    s = InProcess(artefacts.index, tmp_path / "store", archive_roots=(str(root),))
    try:
        c = s.client
        for name, what in (("extlink.hdf5", "is in another file"), ("vds.hdf5", "is a virtual dataset")):
            with pytest.raises(grpc.RpcError) as e:
                c.rerank(name)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and what in e.value.details(), e.value.details()
            with pytest.raises(InvalidInput, match=what):  # (qoq rank reads it as RerankArchive does)
                read_archive(root / name)
        assert c.rerank("ok.hdf5").n_trajectories == len(artefacts.trajectories)
        with pytest.raises(grpc.RpcError) as e:
            c.rerank("wide.zarr")
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and e.value.details().startswith("wide.zarr: ")
        with pytest.raises(grpc.RpcError) as e:
            c.rerank("ok.hdf5", budget=len(artefacts.trajectories) + 1)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "is more than the" in e.value.details()
        monkeypatch.setattr(admin, "CHUNK_BYTES", 1)  # (256 pairs a chunk, the least)
        updates = []
        r = c.rerank("long.zarr", on_progress=updates.append)
        assert r.n_trajectories == 2 and [u.done_trajectories for u in updates] == [0, 1, 2]
    finally:
        s.close()


def test_a_validation_trajectory_sent_without_an_id_takes_its_validation_id(server, artefacts):
    """The proto says validation_id defaults to the trajectory id; a trajectory sent with only a validation_id
    was refused "trajectory id must be a non-empty string" (the validation-update hunt)."""
    t = artefacts.validation[2]
    r = server.client.add_validation("", t.obs, t.action, validation_id="by_vid")
    assert r.validation_id == "by_vid" and r.n_vectors == len(t.obs)
    with pytest.raises(grpc.RpcError) as e:  # neither: said
        server.client.add_validation("", t.obs, t.action)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "trajectory" in e.value.details()
