"""The benchmarks' timer: the best of a few rounds of repeated calls (the least-disturbed round on a
shared, noisy machine), after one call to warm up."""
from __future__ import annotations

import time
from typing import Callable


def best_ms(f: Callable[[], object], reps: int, rounds: int = 5) -> float:
    """Milliseconds per call of ``f``: the best of ``rounds`` rounds of ``reps`` calls."""
    f()
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            f()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best * 1e3
