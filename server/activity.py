"""``activity.json`` beside a pair store: each open trajectory's idle time (seconds the server was up since its
last stored pair) and its stored pairs then, written every ~30 s while the server runs and at close, so
``TrajectoryScore.idle_s`` -- and ``qoq discard --idle-over`` -- outlive a restart. Time the server was down is
not idle time: a station cannot send to a server that is not there. A take with more pairs at open than the file
recorded (stored after its last write: a crash) counts from the start. Best effort: a file missing or unreadable
(said) makes idle times count from the start; either way a take is only kept longer."""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Callable

from qoq.indexer.files import atomic_path, read_json, strict_dumps

log = logging.getLogger(__name__)

FILE = "activity.json"
FORMAT = "qoq.activity/1"
EVERY_S = 30.0


def read(store_dir: Path) -> dict[str, tuple[float, int]]:
    """``{trajectory_id: (idle seconds, stored pairs then)}`` as recorded ({} when there is no file, or it does
    not read)."""
    path = store_dir / FILE
    if not path.exists():
        return {}
    try:
        raw = read_json(path, "activity file")
        if not isinstance(raw, dict) or raw.get("format") != FORMAT or not isinstance(raw.get("open"), dict):
            raise ValueError("not a QoQ activity file")
    except Exception as e:  # noqa: BLE001 -- any damage: idle times count from the start, nothing else changes
        log.warning("%s: %s; open trajectories' idle times count from this start", path, e)
        return {}
    out = {}
    for tid, v in raw["open"].items():
        if isinstance(v, list) and len(v) == 2 and _number(v[0]) and math.isfinite(v[0]) and v[0] >= 0 \
                and _number(v[1]) and v[1] == int(v[1]):
            out[str(tid)] = (float(v[0]), int(v[1]))
    return out


def write(store_dir: Path, idle: dict[str, tuple[float, int]], check: Callable[[], None] = lambda: None) -> None:
    """Replace ``store_dir``'s file with ``idle`` (``{trajectory_id: (idle seconds, stored pairs)}``); ``check``
    runs just before the write, after the text is built."""
    text = strict_dumps({"format": FORMAT, "open": {k: [round(s, 3), n] for k, (s, n) in idle.items()}})
    check()
    with atomic_path(store_dir / FILE) as tmp:
        tmp.write_text(text)


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class ActivityWriter:
    """Writes ``idle()``'s ``{trajectory_id: (idle seconds, stored pairs)}`` (the open trajectories) at most every
    ``every_s``, or at once with ``force``; ``check`` (the store's presence check) runs just before the write,
    after the table is built (never into a folder that replaced the store's meanwhile). A failed write is said
    once (per error) and tried again next time."""

    def __init__(self, store_dir: Path, idle: Callable[[], dict[str, tuple[float, int]]], check: Callable[[], None],
                 every_s: float | None = None) -> None:
        self.path, self.idle, self.check = store_dir / FILE, idle, check
        self.every_s = EVERY_S if every_s is None else every_s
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
            write(self.path.parent, idle, self.check)
        except OSError as e:
            if str(e) not in self._said:
                self._said.add(str(e))
                log.warning("%s: could not record the open trajectories' idle times (%s); tried again every %g s",
                            self.path, e, self.every_s)
