"""benchmarks/serve.py's CPU-time ceiling: the served rate on this machine cannot exceed
cores / (transport CPU per pair + in-process CPU per pair)."""
from __future__ import annotations

import os

from repo_scripts import load_script


def test_cpu_bound_ceiling():
    serve = load_script("benchmarks/serve.py")
    r = serve.cpu_bound({"server_cpu_us_per_pair": 300.0, "client_cpu_us_per_pair": 100.0}, 4000.0)
    assert r["echo_16_transport_cpu_us_per_pair"] == 400.0
    assert r["in_process_batch16_cpu_us_per_pair"] == 250.0
    cores = os.cpu_count() or 1
    assert abs(r["cpu_bound_ceiling_16_pairs_per_s"] - cores * 1e6 / 650.0) < 1e-6
    assert abs(r["cpu_bound_ceiling_16_vs_in_process_batch16"] - cores * 1e6 / 650.0 / 4000.0) < 1e-9
