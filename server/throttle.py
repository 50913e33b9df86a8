"""One log line per interval for an event that may come in a storm (calls with a stale token, calls refused for a
full disk): each line counts the events held back since the one before."""
from __future__ import annotations

import math
import threading
import time


class Throttle:
    def __init__(self, every: float) -> None:
        self.every = every
        self._lock = threading.Lock()
        self._held, self._at = 0, -math.inf  # events held back since the last line, its time

    def tick(self) -> tuple[bool, int, float]:
        """Count an event: ``(say it, events held back before it, seconds since the line before)``."""
        with self._lock:
            now = time.monotonic()  # (looked up at each call: tests fake the clock)
            if now - self._at < self.every:
                self._held += 1
                return False, 0, 0.0
            held, since = self._held, now - self._at
            self._held, self._at = 0, now
            return True, held, since
