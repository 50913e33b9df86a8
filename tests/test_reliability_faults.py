"""Fault injection: SIGKILL the server at random points while stations stream; they reconnect and
resend; every acknowledged pair is stored exactly once and scores equal a from-scratch rescoring."""
from __future__ import annotations

from repo_scripts import load_script
from server_fixtures import artefacts  # noqa: F401


def reliability():
    return load_script("benchmarks/reliability.py")


def test_kill_restart_cycles_lose_nothing_acknowledged(artefacts, tmp_path):
    r = reliability().fault_injection(artefacts.index, tmp_path, cycles=3, stations=4, steps=30, hz=100.0,
                                      gap=(0.4, 1.0), seed=1)
    assert r["cycles_survived"] == 3 and not r["errors"], r
    assert r["exactly_once"], r
    assert r["trajectories"] >= 4 and r["pairs_acknowledged"] == r["pairs_stored"] == r["server_stored_pairs"], r
    assert r["reconnects"] >= 1, r  # the kills did hit open streams
    assert r["max_abs_score_error"] <= 1e-5
