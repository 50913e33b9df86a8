"""benchmarks/grow.py at toy size: both growable arrays it compares hold every appended row, and its
first-touch measurement reports rates."""
from __future__ import annotations

import numpy as np
from repo_scripts import load_script


def test_grow_benchmark_rounds_and_first_touch():
    grow = load_script("benchmarks/grow.py")
    for cls in (grow._Grow, grow._DoublingGrow, grow._PlainGrow):
        r = grow.grow_round(cls, appends=1500, rate=1e6, dim=8)
        assert r["rows"] == 1500 and r["max_ms"] >= r["p99_ms"] >= 0 and r["cpu_s_per_1000_appends"] >= 0
    plain = grow._PlainGrow(np.zeros((0, 2), np.float32))
    plain.extend(np.ones((900, 2), np.float32))
    assert plain._next is None  # the plain array prepares nothing ahead (the comparison's point)
    t = grow.first_touch(mb=4)
    assert t["fresh_mb_per_s"] > 0 and t["mapped_mb_per_s"] > 0
