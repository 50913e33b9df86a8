"""TrajectoryScore.station: the station that sent a take's first pair (its token's name, a certificate's, or the
peer), kept across a restart and a compaction; ``qoq top --by-station`` ranks stations by their takes. Both
servers."""
from __future__ import annotations

import json
import math

import pytest

from qoq.cli.main import main
from qoq.cli.top import UNKNOWN_STATION, station_rows
from qoq.client import connect
from qoq.server.storestate import CHECKSUM, state_checksum
from server_fixtures import InProcess, artefacts  # noqa: F401


def _stream(client, trajs, unary: bool = False) -> None:
    for t in trajs:
        if unary:
            client.score_pairs([(t.trajectory_id, i, t.obs[i], t.action[i]) for i in range(len(t))])
            client.finish(t.trajectory_id)
            continue
        with client.open(t.trajectory_id) as s:
            for o, a in zip(t.obs, t.action):
                s.send(o, a)
            s.finish()


@pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])
def test_each_take_names_its_station_through_a_restart(artefacts, tmp_path, capsys, aio):  # noqa: F811
    tokens = tmp_path / "tokens"
    tokens.write_text("alpha tok-a\nbeta tok-b\n")
    trajs = artefacts.trajectories
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), client_token="tok-a", aio=aio)
    beta = connect(s.addr, "tok-b")
    try:
        _stream(s.client, trajs[:3])
        _stream(beta, trajs[3:5], unary=True)  # (ScorePairs records it too)
        beta.score_pairs([(trajs[0].trajectory_id, 0, trajs[0].obs[0], trajs[0].action[0])])  # (a resend: no change)
        want = {t.trajectory_id: "token:alpha" for t in trajs[:3]} | {t.trajectory_id: "token:beta" for t in trajs[3:5]}
        got = {e.trajectory_id: e.station for e in s.client.ranking()}
        assert got == want
        assert s.client.get_trajectory(trajs[4].trajectory_id).trajectory.station == "token:beta"
        assert main(["top", "--server", s.addr, "--token", "tok-a", "--by-station"]) == 0
        out = capsys.readouterr().out.splitlines()
        rows = station_rows(s.client.ranking())
        assert out[0].startswith("5 trajectories from 2 stations")
        assert [ln.split()[0] for ln in out[2:]] == [r["station"] for r in rows]
        assert main(["top", "--server", s.addr, "--token", "tok-a"]) == 0
        assert "token:alpha" in capsys.readouterr().out
    finally:
        beta.close()
        s.close()
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), client_token="tok-a", aio=aio)
    try:
        assert {e.trajectory_id: e.station for e in s.client.ranking()} == want
    finally:
        s.close()


def test_station_rows_add_up_and_rank_by_mean():
    class E:
        def __init__(self, tid, station, score, rank, finished=True, in_budget=False):
            self.trajectory_id, self.station, self.score, self.rank = tid, station, score, rank
            self.finished, self.in_budget = finished, in_budget

    rows = station_rows([E("a", "s1", 0.2, 3), E("b", "s2", 0.9, 1, in_budget=True), E("c", "s1", 0.4, 2, False, True),
                         E("d", "", math.nan, 0, False), E("e", "s2", 0.1, 4)])
    assert [r["station"] for r in rows] == ["s2", "s1", UNKNOWN_STATION]
    assert rows[0] == {"station": "s2", "takes": 2, "finished": 2, "in_budget": 1, "best": 1, "mean_score": 0.5}
    assert rows[1]["takes"] == 2 and rows[1]["finished"] == 1 and rows[1]["best"] == 2
    assert math.isclose(rows[1]["mean_score"], 0.3) and math.isnan(rows[2]["mean_score"]) and rows[2]["best"] == 0


def test_a_store_from_before_stations_opens_with_them_unknown(artefacts, tmp_path, capsys):  # noqa: F811
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        _stream(s.client, artefacts.trajectories[:2])
        assert {e.station for e in s.client.ranking()} == {"peer:ipv4:127.0.0.1"}  # (insecure: the peer's address)
    finally:
        s.close()
    path = tmp_path / "store" / "state.json"
    d = json.loads(path.read_text())
    d.pop(CHECKSUM)
    assert d.pop("stations")
    path.write_text(json.dumps({**d, CHECKSUM: state_checksum(d)}))
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        assert {e.station for e in s.client.ranking()} == {""}
        assert main(["top", "--server", s.addr, "--by-station"]) == 0
        assert UNKNOWN_STATION in capsys.readouterr().out
        assert main(["top", "--server", s.addr, "--by-station", "-n", "3"]) == 2
        assert "takes neither -n nor --out" in capsys.readouterr().err
    finally:
        s.close()


def test_stations_outlive_a_kill_once_folded(artefacts, tmp_path):  # noqa: F811
    import signal
    import time

    from server_fixtures import start_subprocess

    p, addr = start_subprocess(artefacts.index, tmp_path / "store", "--insecure", "--featurizer-process", "off")
    try:
        c = connect(addr)
        t = artefacts.trajectories[1]
        s = c.open(t.trajectory_id)  # (open, never finished: nothing commits it but the folds)
        for i in range(3):
            s.send(t.obs[i], t.action[i])
        s.close()
        c.close()
        time.sleep(1.5)  # (a fold or two: the stations are committed with it)
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        assert [(e.station, e.n_pairs) for e in s.client.ranking()] == [("peer:ipv4:127.0.0.1", 3)]
    finally:
        s.close()


def test_the_station_that_stores_a_first_pair_is_the_ones_recorded(artefacts, tmp_path, monkeypatch):  # noqa: F811
    """A first pair refused after it was queued (a full disk) left its caller's station on the take, and the station
    that stored step 0 afterwards was not the one recorded."""
    import errno

    from qoq.indexer.engine import Engine
    from qoq.server.core import LiveScorer
    from qoq.server.store import PairStore

    t = artefacts.trajectories[0]
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        real, calls = PairStore.append, []

        def full_once(self, *a, **k):
            calls.append(1)
            if len(calls) == 1:
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(self, *a, **k)

        monkeypatch.setattr(PairStore, "append", full_once)
        with pytest.raises(Exception):
            sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])], "token:alpha")[0].result(30)
        sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])], "token:beta")[0].result(30)
        assert sc.pairs.stations([t.trajectory_id]) == {t.trajectory_id: "token:beta"}
        sc.submit([(t.trajectory_id, 1, t.obs[1], t.action[1])], "token:gamma")[0].result(30)  # (a later pair: no change)
        assert sc.pairs.stations([t.trajectory_id]) == {t.trajectory_id: "token:beta"}
        sc.store.commit()
        assert json.loads((tmp_path / "store" / "state.json").read_text())["stations"] == ["token:beta"]
    finally:
        sc.close()


def test_a_store_without_stations_writes_none_and_a_newer_ones_state_is_refused_as_such(artefacts, tmp_path):  # noqa: F811
    """No station known (in-process calls): state.json has no stations key, so a QoQ from before them opens it; a
    field this QoQ does not know is a newer QoQ's, said so (not 'corrupt: restore a backup')."""
    from qoq.indexer.engine import Engine
    from qoq.indexer.errors import CorruptArtefact
    from qoq.server.core import LiveScorer

    t = artefacts.trajectories[0]
    sc = LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))
    try:
        sc.submit([(t.trajectory_id, 0, t.obs[0], t.action[0])])[0].result(30)
    finally:
        sc.close()
    path = tmp_path / "store" / "state.json"
    d = json.loads(path.read_text())
    assert "stations" not in d and d["trajectories"] == [t.trajectory_id]
    d.pop(CHECKSUM)
    d["shards"] = [1]
    path.write_text(json.dumps({**d, CHECKSUM: state_checksum(d)}))
    with pytest.raises(CorruptArtefact, match="written by a newer QoQ .*shards"):
        LiveScorer(Engine.load(artefacts.index), str(tmp_path / "store"))


@pytest.mark.parametrize("aio", [False, True], ids=["sync", "aio"])
def test_a_station_names_itself_beside_what_the_server_knows_it_as(artefacts, tmp_path, capsys, aio):  # noqa: F811
    """connect(station=) names every call, open(station=) one stream, qoq stream --station-name its threads; the
    name follows what the server authenticated ('token:alpha/cell-3'); a bad one is refused at both ends."""
    import grpc

    tokens = tmp_path / "tokens"
    tokens.write_text("alpha tok-a\n")
    trajs = artefacts.trajectories
    s = InProcess(artefacts.index, tmp_path / "store", tokens=str(tokens), client_token="tok-a", aio=aio)
    cell = connect(s.addr, "tok-a", station="cell-3")
    try:
        _stream(cell, trajs[:1])
        _stream(cell, trajs[1:2], unary=True)
        with cell.open(trajs[2].trajectory_id, station="cell-4") as st:
            st.send(trajs[2].obs[0], trajs[2].action[0])
        got = {e.trajectory_id: e.station for e in s.client.ranking()}
        assert got == {trajs[0].trajectory_id: "token:alpha/cell-3", trajs[1].trajectory_id: "token:alpha/cell-3",
                       trajs[2].trajectory_id: "token:alpha/cell-4"}
        assert main(["stream", "--server", s.addr, "--token", "tok-a", "--archive", str(artefacts.archive), "--hz", "0",
                     "--stations", "2", "--prefix", "r/", "--station-name", "bench", "--quiet"]) == 0
        names = {e.station for e in s.client.ranking() if e.trajectory_id.startswith("r/")}
        assert names == {"token:alpha/bench-0", "token:alpha/bench-1"}
        with pytest.raises(ValueError, match="printable ASCII without '/'"):
            connect(s.addr, "tok-a", station="a/b")
        raw = s.client.stub  # (a caller that skips the client's check: INVALID_ARGUMENT, nothing stored)
        with pytest.raises(grpc.RpcError) as e:
            raw.ScorePairs(__import__("qoq.client.messages", fromlist=["x"]).score_pairs_request(
                [("zz", 0, trajs[3].obs[0], trajs[3].action[0])]),
                metadata=(("authorization", "Bearer tok-a"), ("qoq-station", "x" * 65)), timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "qoq-station" in e.value.details()
        assert "zz" not in {e.trajectory_id for e in s.client.ranking()}
    finally:
        cell.close()
        s.close()


def test_a_reconnecting_station_keeps_its_name_and_a_name_given_twice_is_refused(artefacts, tmp_path):  # noqa: F811
    import grpc

    from qoq.client.messages import score_pairs_request

    t = artefacts.trajectories[0]
    s = InProcess(artefacts.index, tmp_path / "store")
    try:
        st = s.client.station(t.trajectory_id, station="cell-9")
        for i in range(3):
            st.send(t.obs[i], t.action[i])
        st.finish()
        assert s.client.get_trajectory(t.trajectory_id).trajectory.station == "peer:ipv4:127.0.0.1/cell-9"
        with pytest.raises(ValueError):
            s.client.station("x", station="a/b")
        req = score_pairs_request([("twice", 0, t.obs[0], t.action[0])])
        with pytest.raises(grpc.RpcError) as e:
            s.client.stub.ScorePairs(req, metadata=(("qoq-station", "a/b"), ("qoq-station", "ok")), timeout=10)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "given 2 times" in e.value.details()
    finally:
        s.close()
