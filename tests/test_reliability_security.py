"""TLS, mutual TLS, token auth (missing, wrong, revoked by reload), per-station limits, archive roots."""
from __future__ import annotations

import os
import time

import grpc
import pytest

from server_fixtures import InProcess, pki as make_pki, rpc_code as _code, artefacts  # noqa: F401

S = grpc.StatusCode
OK = ([0.0] * 5, [0.0] * 2)


def test_tls_tokens_revocation_and_plaintext(artefacts, tmp_path):
    from qoq.client import connect

    pki = make_pki(tmp_path)
    tokens = tmp_path / "tokens"
    tokens.write_text("station_a tok-a\nstation_b tok-b\n")
    tls = {"root_cert": pki["ca"], "server_name": "localhost"}
    s = InProcess(artefacts.index, tmp_path / "store", insecure=False, tls_cert=str(pki["server"][0]),
                  tls_key=str(pki["server"][1]), tokens=str(tokens), tokens_check_every=0.0,
                  client_token="tok-a", client_kw=tls)
    try:
        b = connect(s.addr, "tok-b", **tls)
        assert s.client.score_pairs([("a", 0, *OK)])[0].n_pairs == 1 and b.info().n_stored_pairs == 1
        for token in (None, "wrong", "tok-a "[:-1] + "x"):
            c = connect(s.addr, token, **tls)
            assert _code(c.info) == S.UNAUTHENTICATED
            assert _code(lambda: c.open("y").send(*OK)) == S.UNAUTHENTICATED
            c.close()
        # revoke tok-b by rewriting the file (mtime change), then by SIGHUP-style reload()
        tokens.write_text("station_a tok-a\n")
        os.utime(tokens, ns=(time.time_ns(), time.time_ns() + 10**9))
        assert _code(b.info) == S.UNAUTHENTICATED
        assert s.client.info().n_stored_pairs == 1
        tokens.write_text("station_a tok-a\nstation_c tok-c\n")
        assert s.running.reload_tokens()
        assert connect(s.addr, "tok-c", **tls).info().n_stored_pairs == 1
        tokens.write_text("this line is broken\n")  # an unparsable file keeps the previous table
        assert not s.running.reload_tokens() and s.client.info().n_stored_pairs == 1
        b.close()
        with pytest.raises(ConnectionError, match="a TLS server needs --tls-root"):  # plaintext against TLS
            connect(s.addr, "tok-a", wait_ready=1.0)  # (it never becomes ready: the message says why it may be)
        with pytest.raises(ConnectionError, match="is its certificate"):  # not trusting the server's CA
            connect(s.addr, "tok-a", root_cert=pki["rogue"][0], server_name="localhost", wait_ready=1.0)
    finally:
        s.close()


@pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])
def test_a_revoked_token_ends_its_open_stream(artefacts, tmp_path, aio):
    """The interceptor sees a call as it starts; a stream opened before the revocation ends at its next pair."""
    from qoq.client import connect

    tokens = tmp_path / "tokens"
    tokens.write_text("station_a tok-a\nstation_b tok-b\n")
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), tokens_check_every=0.0,
                  client_token="tok-a", aio=aio)
    try:
        b = connect(s.addr, "tok-b")
        with s.client.open("a") as ta, b.open("b") as tb:
            assert ta.send(*OK).n_pairs == 1 and tb.send(*OK).n_pairs == 1
            tokens.write_text("station_a tok-a\n")
            os.utime(tokens, ns=(time.time_ns(), time.time_ns() + 10**9))
            assert _code(lambda: tb.send(*OK)) == S.UNAUTHENTICATED
            assert ta.send(*OK).n_pairs == 2  # the other station's stream goes on
            tokens.write_text("")  # a file caught empty (truncated mid-rewrite): new calls are refused, no stream ends
            os.utime(tokens, ns=(time.time_ns(), time.time_ns() + 2 * 10**9))
            assert _code(s.client.info) == S.UNAUTHENTICATED
            assert ta.send(*OK).n_pairs == 3
        tokens.write_text("station_a tok-a\n")
        os.utime(tokens, ns=(time.time_ns(), time.time_ns() + 3 * 10**9))
        assert s.client.get_trajectory("b").trajectory.n_pairs == 1  # nothing of the revoked stream after it
        b.close()
    finally:
        s.close()


def test_the_interceptor_and_the_stream_guard_read_the_same_authorization_entry():
    """The interceptor took the last 'authorization' entry, the guard the first: with two (a proxy adding
    one) every stream ended at its first pair, or the guard watched a token the interceptor never checked."""
    from types import SimpleNamespace

    from qoq.server.auth import TokenAuth
    from qoq.server.exceptions import Unauthenticated

    auth = TokenAuth({"good": "a"})
    for md, ok in (((("authorization", "Bearer good"), ("authorization", "Bearer bad")), True),
                   ((("authorization", "Bearer bad"), ("authorization", "Bearer good")), False)):
        call = SimpleNamespace(method="/qoq.v1.Scoring/ScoreStream", invocation_metadata=md)
        assert (auth.denial(call) is None) == ok
        if ok:
            auth.guard(md)()  # (raises if it watched the other entry)
        else:
            with pytest.raises(Unauthenticated):
                auth.guard(md)()


def test_a_removed_tokens_file_is_logged_as_gone_and_a_bad_set_name_is_a_value_error(tmp_path, caplog):
    """A removed tokens file was logged "reloaded 0 tokens from ..."; ``remove_validation(which='pos')`` raised a
    bare KeyError (a user walkthrough)."""
    import logging

    from qoq.client import connect
    from qoq.server.auth import TokenAuth

    f = tmp_path / "tokens"
    f.write_text("a tok-a\n")
    auth = TokenAuth.from_file(f)
    f.unlink()
    with caplog.at_level(logging.WARNING, logger="qoq.server.auth"):
        assert auth.reload() and auth.tokens == {}
    assert f"tokens file {f} is gone: every station's token is revoked" in caplog.text
    c = connect("127.0.0.1:1", wait_ready=None)
    try:
        for call in (c.remove_validation, lambda v, which: c.add_validation(v, stored=True, which=which)):
            with pytest.raises(ValueError, match="which='pos': the validation set is 'positive' or 'negative'"):
                call("v", which="pos")
    finally:
        c.close()


def test_mutual_tls(artefacts, tmp_path):
    from qoq.client import connect

    pki = make_pki(tmp_path)
    s = InProcess(artefacts.index, tmp_path / "store", insecure=False, tls_cert=str(pki["server"][0]),
                  tls_key=str(pki["server"][1]), tls_client_ca=str(pki["ca"]),
                  client_kw={"root_cert": pki["ca"], "server_name": "localhost", "client_cert": pki["client"][0],
                             "client_key": pki["client"][1]})
    try:
        assert s.client.score_pairs([("m", 0, *OK)])[0].n_pairs == 1
        with pytest.raises(ConnectionError, match="require client certificates"):  # the message says what may lack
            connect(s.addr, root_cert=pki["ca"], server_name="localhost", wait_ready=2.0)
        for kw in ({}, {"client_cert": pki["rogue"][0], "client_key": pki["rogue"][1]}):
            with pytest.raises((ConnectionError, grpc.RpcError)):  # no cert / a cert the CA did not sign
                c = connect(s.addr, root_cert=pki["ca"], server_name="localhost", wait_ready=2.0, **kw)
                c.info()
    finally:
        s.close()


def test_rate_and_size_limits_per_station(artefacts, tmp_path):
    from qoq.client import connect

    tokens = tmp_path / "tokens"
    tokens.write_text("fast tok-f\nslow tok-s\n")
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), rate_limit=1.0, rate_burst=10.0,
                  max_pairs_per_call=8, client_token="tok-f")
    try:
        c = s.client
        assert _code(c.score_pairs, [("big", i, *OK) for i in range(9)]) == S.INVALID_ARGUMENT  # never passes
        assert len(c.score_pairs([("f", i, *OK) for i in range(8)])) == 8
        assert _code(c.score_pairs, [("f", i, *OK) for i in range(8, 14)]) == S.RESOURCE_EXHAUSTED  # burst used up
        # (6 > the 2 left: a refill to 6 takes 4 s, not the 1 s a stalled box could take before a call of 3)
        with pytest.raises(grpc.RpcError) as e:  # a stream is limited too
            st = c.open("f2")
            for _ in range(5):
                st.send(*OK)
        assert e.value.code() == S.RESOURCE_EXHAUSTED
        other = connect(s.addr, "tok-s")  # another station has its own bucket
        assert len(other.score_pairs([("s", i, *OK) for i in range(8)])) == 8
        other.close()
        time.sleep(2.1)  # the bucket refills at 1 pair/s (slow, so a busy machine's pauses cannot refill it early)
        assert len(c.score_pairs([("f", 8, *OK), ("f", 9, *OK)])) == 2
    finally:
        s.close()


def test_a_refused_call_costs_the_station_no_rate(artefacts, tmp_path):
    """The rate was charged before the scorer could refuse the call: a station refused for a full queue (or a
    bad pair) then found itself over its rate for pairs never queued."""
    s = InProcess(artefacts.index, tmp_path / "store", rate_limit=0.5, rate_burst=4.0)
    try:
        c = s.client
        for _ in range(3):  # 3 x 3 pairs refused (out of order): 9 > the burst of 4 had they been charged
            assert _code(c.score_pairs, [("r", i + 1, *OK) for i in range(3)]) == S.INVALID_ARGUMENT
        assert len(c.score_pairs([("r", i, *OK) for i in range(4)])) == 4  # the whole burst is still there
        assert _code(c.score_pairs, [("r", 4, *OK)]) == S.RESOURCE_EXHAUSTED  # (and it is used up)
    finally:
        s.close()


def test_a_call_larger_than_the_burst_says_split_it(artefacts, tmp_path):
    """The bucket never holds more than the burst: such a call was refused for ever as 'slow down';
    it is INVALID_ARGUMENT (clients do not retry it), not the retryable RESOURCE_EXHAUSTED."""
    from qoq.indexer.errors import InvalidInput
    from qoq.server.limits import Limits, StationLimiter

    s = InProcess(artefacts.index, tmp_path / "store", rate_limit=20.0)
    try:
        with pytest.raises(grpc.RpcError) as e:
            s.client.score_pairs([("big", i, *OK) for i in range(65)])
        assert e.value.code() == S.INVALID_ARGUMENT and "at most 64 (the burst): split the call" in e.value.details()
        assert len(s.client.score_pairs([("big", i, *OK) for i in range(64)])) == 64
    finally:
        s.close()
    with pytest.raises(InvalidInput, match="exceeds the rate limit's burst 64"):
        StationLimiter(Limits(max_pairs_per_call=100, rate=20.0))
    with pytest.raises(InvalidInput, match="below one pair"):
        StationLimiter(Limits(rate=20.0, burst=0.5))


def test_rerank_paths_confined_to_archive_roots(artefacts, tmp_path):
    root = tmp_path / "archives"
    root.mkdir()
    (root / "ok.zarr").symlink_to(artefacts.archive, target_is_directory=True)  # link out of the root
    outside = tmp_path / "outside"
    outside.mkdir()
    import shutil

    shutil.copytree(artefacts.archive, root / "real.zarr")
    (root / "real2.zarr").mkdir()
    s = InProcess(artefacts.index, tmp_path / "store", archive_roots=(str(root),))
    none = InProcess(artefacts.index, tmp_path / "store2")
    try:
        c = s.client
        assert c.rerank(str(root / "real.zarr")).n_trajectories == len(artefacts.trajectories)
        assert c.rerank("real.zarr").n_trajectories == len(artefacts.trajectories)  # relative to the root
        assert _code(c.rerank, str(root / ".." / "outside")) == S.INVALID_ARGUMENT
        assert _code(c.rerank, "../outside") == S.INVALID_ARGUMENT
        assert _code(c.rerank, str(artefacts.archive)) == S.PERMISSION_DENIED
        assert _code(c.rerank, str(root / "ok.zarr")) == S.PERMISSION_DENIED  # symlink escape
        (root / "real2.zarr" / "data").symlink_to(artefacts.archive / "data", target_is_directory=True)
        assert _code(c.rerank, str(root / "real2.zarr")) == S.PERMISSION_DENIED  # a link inside the archive
        assert _code(c.rerank, "/etc/passwd") == S.PERMISSION_DENIED
        assert _code(none.client.rerank, str(root / "real.zarr")) == S.PERMISSION_DENIED  # no roots: refused
    finally:
        s.close()
        none.close()
