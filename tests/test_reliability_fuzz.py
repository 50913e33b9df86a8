"""Property-based fuzzing of request messages: wrong shapes, NaN/Inf, huge/empty arrays, unknown ids,
out-of-order and duplicate steps, oversize messages. Each input gets its documented status code
and the server stays healthy (health SERVING, memory bounded) afterwards."""
from __future__ import annotations

import math
import resource
import uuid

import grpc
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server_fixtures import ACT_DIM, OBS_DIM, InProcess, artefacts  # noqa: F401

S = grpc.StatusCode
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
floats32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
finite32 = st.floats(width=32, min_value=-1e3, max_value=1e3)


def bad_id(tid: str) -> bool:
    """The proto's id rule: 1 to 256 characters, not all white space, no control characters (Unicode's Cc) nor
    line / paragraph separators (Zl, Zp)."""
    import unicodedata

    return (not tid or len(tid) > 256 or not tid.strip()
            or any(unicodedata.category(ch) in ("Cc", "Zl", "Zp") for ch in tid))


class Model:
    """What the server must have stored: trajectory id -> next step, and (id, step) -> the stored pair's float32
    bits (a resend of a stored step is a duplicate only with the same values)."""

    def __init__(self) -> None:
        self.next: dict[str, int] = {}
        self.bits: dict[tuple[str, int], bytes] = {}

    def expect(self, tid: str, step: int, obs: list, act: list) -> tuple[S, bool]:
        """``(the status the server owes the pair, whether it may instead refuse it as a non-finite gradient)``.
        Finite values beyond float32's comfort (|x| > 1e3, up to 3e38) can overflow the policy's forward or
        backward pass; the server then refuses that pair alone (INVALID_ARGUMENT) and stores nothing of it,
        which ``refused`` rolls back."""
        if bad_id(tid) or step < 0 or len(obs) != OBS_DIM or len(act) != ACT_DIM:
            return S.INVALID_ARGUMENT, False
        if not all(math.isfinite(x) for x in obs + act):
            return S.INVALID_ARGUMENT, False
        nxt = self.next.get(tid, 0)
        if step > nxt:
            return S.INVALID_ARGUMENT, False
        bits = np.asarray(obs + act, np.float32).tobytes()
        if step == nxt:
            self.next[tid] = nxt + 1
            self.bits[(tid, step)] = bits
            return S.OK, max(map(abs, obs + act)) > 1e3
        if self.bits[(tid, step)] != bits:  # another pair under a stored step: refused, nothing added
            return S.INVALID_ARGUMENT, False
        return S.OK, False

    def refused(self, tid: str, step: int) -> None:
        self.next[tid] = step
        del self.bits[(tid, step)]


@pytest.fixture(scope="module")
def fuzz_server(artefacts, tmp_path_factory):
    s = InProcess(artefacts.index, tmp_path_factory.mktemp("fuzz") / "store", max_message_bytes=256 * 1024,
                  client_kw={"max_message_bytes": 8 << 20})
    s.model = Model()
    yield s
    s.close()


def _call(fn, *a, **kw) -> tuple[S, object]:
    try:
        return S.OK, fn(*a, **kw)
    except grpc.RpcError as e:
        return e.code(), e.details()


def _check(model: Model, tid: str, step: int, obs: list, act: list, got: S, r: object) -> None:
    want, may_overflow = model.expect(tid, step, obs, act)
    if may_overflow and got == S.INVALID_ARGUMENT and "gradient is not finite" in str(r):
        model.refused(tid, step)
        return
    assert got == want, (tid, step, len(obs), len(act), r)


pair = st.tuples(
    st.sampled_from(["a", "b", "c", "", "n\nl", "L" * 300]),      # trajectory (or an empty, bad or too long id)
    st.one_of(st.sampled_from([-1, 0, 1, 2]), st.integers(-(2**63), 2**63 - 1)),  # step offset from the next one
    st.one_of(st.lists(finite32, min_size=OBS_DIM, max_size=OBS_DIM), st.lists(floats32, max_size=3 * OBS_DIM)),
    st.one_of(st.lists(finite32, min_size=ACT_DIM, max_size=ACT_DIM), st.lists(floats32, max_size=3 * ACT_DIM)),
)


@SETTINGS
@given(st.lists(pair, min_size=1, max_size=12), st.uuids())
def test_score_pairs_status_codes(fuzz_server, pairs, uid):
    c, model = fuzz_server.client, fuzz_server.model
    for name, off, obs, act in pairs:
        tid = f"{name}-{uid.hex[:6]}" if name else ""
        step = model.next.get(tid, 0) + off if -2 < off < 3 else off
        step = max(-(2**63), min(2**63 - 1, step))
        stored = model.next.get(tid, 0)  # steps [0, stored) are stored: resending one is a duplicate
        got, r = _call(c.score_pairs, [(tid, step, obs, act)])
        _check(model, tid, step, obs, act, got, r)
        if got == S.OK:
            assert r[0].duplicate == (step < stored) and r[0].n_pairs == model.next[tid]


@SETTINGS
@given(st.lists(pair, min_size=1, max_size=8))
def test_stream_ends_with_the_first_bad_pairs_status(fuzz_server, pairs):
    c, model = fuzz_server.client, fuzz_server.model
    tid = f"s-{uuid.uuid4().hex[:8]}"
    stream = c.open(tid)
    for _, off, obs, act in pairs:
        step = model.next.get(tid, 0) + off if -2 < off < 3 else off
        step = max(-(2**63), min(2**63 - 1, step))
        got, r = _call(stream.send, obs, act, step)
        _check(model, tid, step, obs, act, got, r)
        if got != S.OK:
            break
    else:
        stream.close()


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(st.text(max_size=40), st.integers(0, 3))
def test_unknown_ids_and_oversize(fuzz_server, name, kind):
    c = fuzz_server.client
    tid = f"unknown-{name}"
    unknown = S.INVALID_ARGUMENT if bad_id(tid) else S.NOT_FOUND
    assert _call(c.get_trajectory, tid)[0] == unknown
    assert _call(c.finish, tid)[0] == unknown
    assert _call(c.remove_validation, tid, ["positive", "negative"][kind % 2])[0] == unknown
    assert _call(c.add_validation, tid, stored=True)[0] == unknown
    big = [(tid, 0, [0.0] * (70_000 * (kind + 1)), [0.0] * ACT_DIM)]  # > 256 KiB
    assert _call(c.score_pairs, big)[0] == S.RESOURCE_EXHAUSTED
    huge = [(tid, 0, [1.0] * (15_000 * (kind + 1)), [0.0] * ACT_DIM)]  # under the limit, wrong shape
    assert _call(c.score_pairs, huge)[0] == S.INVALID_ARGUMENT
    assert _call(c.get_trajectory, tid)[0] == unknown  # nothing was stored


def test_server_healthy_and_bounded_after_fuzzing(fuzz_server):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    c = fuzz_server.client
    for _ in range(3):  # another round of the heaviest inputs: memory stays put
        assert _call(c.score_pairs, [("x", 0, [0.0] * 200_000, [0.0] * ACT_DIM)])[0] == S.RESOURCE_EXHAUSTED
        assert _call(c.score_pairs, [("x", 0, [1.0] * 60_000, [0.0] * ACT_DIM)])[0] == S.INVALID_ARGUMENT
    h = health_pb2_grpc.HealthStub(c.channel).Check(health_pb2.HealthCheckRequest(service="qoq.v1.Scoring"))
    assert h.status == health_pb2.HealthCheckResponse.SERVING
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) < 200 * 1024  # KiB: < 200 MiB growth
    info = c.info()
    assert info.n_stored_pairs == sum(fuzz_server.model.next.values())  # exactly the accepted new steps
