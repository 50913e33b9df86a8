"""``activity.json`` beside a pair store: each open trajectory's idle time (seconds the server was up since its
last stored pair), written every ~30 s while the server runs and at close, so ``TrajectoryScore.idle_s`` --
and ``qoq discard --idle-over`` -- outlive a restart. Time the server was down is not idle time: a station
cannot send to a server that is not there. Best effort: a file missing or unreadable (said) makes idle times
count from the start, a crash loses up to the last ~30 s of them; either only keeps a take longer."""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Callable

from qoq.indexer.files import read_json, write_json_atomic

log = logging.getLogger(__name__)

FILE = "activity.json"
FORMAT = "qoq.activity/1"
EVERY_S = 30.0


def read(store_dir: Path) -> dict[str, float]:
    """The idle seconds recorded for each open trajectory ({} when there is no file, or it does not read)."""
    path = store_dir / FILE
    if not path.exists():
        return {}
    try:
        raw = read_json(path, "activity file")
        if not isinstance(raw, dict) or raw.get("format") != FORMAT or not isinstance(raw.get("idle_s"), dict):
            raise ValueError("not a QoQ activity file")
    except Exception as e:  # noqa: BLE001 -- any damage: idle times count from the start, nothing else changes
        log.warning("%s: %s; open trajectories' idle times count from this start", path, e)
        return {}
    return {str(k): float(v) for k, v in raw["idle_s"].items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0}


class ActivityWriter:
    """Writes ``idle()``'s ``{trajectory_id: idle seconds}`` (the open trajectories) at most every ``EVERY_S``,
    or at once with ``force``; a failed write is said once (per error) and tried again next time."""

    def __init__(self, store_dir: Path, idle: Callable[[], dict[str, float]], every_s: float | None = None) -> None:
        self.path, self.idle, self.every_s = store_dir / FILE, idle, EVERY_S if every_s is None else every_s
        self._last: float | None = None
        self._said: set[str] = set()

    def maybe_write(self, now: float, force: bool = False) -> None:
        if not force and self._last is not None and now - self._last < self.every_s:
            return
        self._last = now
        idle = self.idle()
        if not idle and not self.path.exists():
            return
        try:
            write_json_atomic(self.path, {"format": FORMAT, "idle_s": {k: round(v, 3) for k, v in idle.items()}},
                              fsync=False, indent=None)
        except OSError as e:
            if str(e) not in self._said:
                self._said.add(str(e))
                log.warning("%s: could not record the open trajectories' idle times (%s); tried again every %g s",
                            self.path, e, self.every_s)
