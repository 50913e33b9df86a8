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
    rows = np.arange(2 * 2500, dtype=np.float32).reshape(-1, 2)  # distinct rows, past several doublings
    for cls in (grow._Grow, grow._DoublingGrow, grow._PlainGrow):
        g = cls(np.zeros((0, 2), np.float32))
        for lo, hi in zip([0, 1, 7, 300, 1100], [1, 7, 300, 1100, 2500]):
            g.extend(rows[lo:hi])
        np.testing.assert_array_equal(g.data, rows)  # (the test used to check only the row counter)
        if cls is grow._PlainGrow:
            assert g._next is None  # the plain array prepares nothing ahead (the comparison's point)
    t = grow.first_touch(mb=4)
    assert t["fresh_mb_per_s"] > 0 and t["mapped_mb_per_s"] > 0
