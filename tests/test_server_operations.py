"""What an operator reads of a running server (the operations walkthrough): which stations a tokens reload added or
revoked, one line per burst of calls with a stale token rather than one per call, timestamped lines."""
from __future__ import annotations

import logging
import types

from qoq.server import auth as auth_mod
from qoq.server.auth import TokenAuth
from server_fixtures import artefacts  # noqa: F401


def test_a_tokens_reload_names_the_stations_it_added_revoked_or_gave_a_new_token(tmp_path, caplog):
    f = tmp_path / "tokens"
    f.write_text("a tok-a\nb tok-b\nc tok-c\n")
    auth = TokenAuth.from_file(f)
    f.write_text("a tok-a\nc tok-c2\nd tok-d\n")
    with caplog.at_level(logging.WARNING, logger="qoq.server.auth"):
        assert auth.reload()
    assert "reloaded 3 tokens" in caplog.text and "(added d; revoked b; new token for c)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="qoq.server.auth"):
        assert auth.reload()
    assert "(no station changed)" in caplog.text


def test_calls_with_a_stale_token_get_one_line_per_ten_seconds_which_counts_them(tmp_path, caplog, monkeypatch):
    """500 calls with a revoked token wrote 500 lines (38 KB): a station retrying at 50 Hz, 330 MB a day."""
    f = tmp_path / "tokens"
    f.write_text("a tok-a\n")
    auth = TokenAuth.from_file(f)
    clock = [1000.0]
    monkeypatch.setattr(auth_mod.time, "monotonic", lambda: clock[0])
    call = types.SimpleNamespace(method="/qoq.v1.Scoring/GetInfo", invocation_metadata=(("authorization", "Bearer old"),))
    with caplog.at_level(logging.WARNING, logger="qoq.server.auth"):
        for _ in range(500):
            assert auth.denial(call) == "invalid token"
            clock[0] += 0.02  # (50 Hz: 10 s)
        clock[0] += 1.0
        assert auth.denial(call) == "invalid token"
    lines = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert len(lines) == 2, lines
    assert lines[0] == "rejected a call to /qoq.v1.Scoring/GetInfo with an unknown or revoked token"
    assert lines[1].startswith("rejected 500 more calls with an unknown or revoked token in the 11 s since the line")


def test_qoq_serve_timestamps_its_warnings_and_says_what_it_stored(artefacts, tmp_path):
    """`qoq serve` never set up logging: its warnings went through Python's last-resort handler, with no time
    and no level; and it said nothing of normal work (0 bytes of log per 1,000 pairs): --stats-every."""
    import time

    import re
    import signal

    import grpc

    from qoq.client import connect
    from server_fixtures import start_subprocess

    (tmp_path / "tokens").write_text("a tok-a\n")
    p, addr = start_subprocess(artefacts.index, tmp_path / "store", "--insecure", "--tokens", str(tmp_path / "tokens"),
                               "--stats-every", "1")
    try:
        ok = connect(addr, "tok-a")
        ok.score_pairs([("t", i, [0.1 * i] * 5, [0.0, 0.0]) for i in range(7)])
        ok.close()
        time.sleep(2.5)
        c = connect(addr, "stale")
        try:
            c.info()
        except grpc.RpcError as e:
            assert e.code() == grpc.StatusCode.UNAUTHENTICATED
        c.close()
    finally:
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err[-2000:]
    assert re.search(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} WARNING qoq\.server\.auth: rejected a call to "
                     r"/qoq\.v1\.Scoring/GetInfo", err, re.M), err[-2000:]
    said = re.findall(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d stats: (\d+) pairs scored in \d+ s .*GiB free$", err, re.M)
    assert said and int(said[0]) == 7, err[-2000:]  # (one line: none while nothing more was stored)
    assert len(said) == 1


def test_a_full_disk_is_said_once_per_ten_seconds_with_the_calls_refused(caplog, monkeypatch):
    """Each station's retry on a full disk wrote a line, beside one for each window it could not rebuild and a
    traceback (89 lines for one trajectory in the walkthrough's log)."""
    import errno
    import os
    import time

    from qoq.server import errors

    clock = [500.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(errors, "_disk_full_said", errors.Throttle(errors.DISK_FULL_EVERY_S))
    e = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    with caplog.at_level(logging.ERROR, logger="qoq.server.errors"):
        for _ in range(40):
            errors.say_disk_full(e)
            clock[0] += 0.5
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and lines[0].startswith("the store's disk is full: [Errno 28]")
    assert "(20 calls refused for it in the 10 s since the line before)" in lines[1]
