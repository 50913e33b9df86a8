"""Files QoQ writes beside its arrays: strict JSON (NaN/Inf as null), written atomically (a temp file renamed
into place), read back with a clear error, and the check before replacing a path that may not be ours."""
from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import CorruptArtefact, InvalidInput


def refuse_to_replace(path: str | os.PathLike, what: str, is_ours) -> None:
    """An existing ``path`` may be replaced only when ``is_ours(path)`` (a ``what`` QoQ wrote) or it
    is an empty directory: anything else is a user's file or folder given by mistake."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return
    if not path.is_dir():
        raise InvalidInput(f"{path} is a file, not a {what} (a directory): refusing to replace it")
    if any(path.iterdir()) and not is_ours(path):
        raise InvalidInput(f"{path} exists and is not a {what}: refusing to replace it; choose another path "
                           "or remove it")


def strict_json(obj: object) -> object:
    """``obj`` with every NaN/Inf float as None: strict JSON (what jq, JavaScript and Go read) has no
    NaN token, and an undefined metric (e.g. a success rate over zero episodes) is null there."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    return obj


def strict_dumps(obj: object, **kw: object) -> str:
    """``json.dumps(strict_json(obj), allow_nan=False, **kw)``, walking ``obj`` in Python only when it holds a
    NaN/Inf (a server's state.json of 100k trajectory ids was walked twice at every commit: 86 % of its time)."""
    try:
        return json.dumps(obj, allow_nan=False, **kw)
    except ValueError:  # (a NaN or Inf somewhere)
        return json.dumps(strict_json(obj), allow_nan=False, **kw)


_TEMP = re.compile(r"\.(?P<name>.+?)\.(?:(?P<pid>[0-9]+)-[0-9a-f]{8}\.)?tmp(?:\.\w+)?")
_MAX_NAME = 200  # of a target's name in its temp file's (255 bytes a name on most file systems)
STALE_AFTER_S = 60.0  # a dead writer's temp file is removed once this old (a writer on another host: its pid
#                       is not ours to check, and its write has had a minute)


def _temp_stem(name: str) -> str:
    if len(name.encode()) <= _MAX_NAME:
        return f".{name}"
    return f".{name.encode()[:_MAX_NAME - 9].decode(errors='ignore')}~{hashlib.sha1(name.encode()).hexdigest()[:8]}"


def stale_temp(path: Path) -> bool:
    """``path`` is a temp file :func:`atomic_path` made whose writer is gone (killed mid-write: not running here,
    and the file over a minute old; or the fixed name of QoQ before 2026-12-25, as old)."""
    m = _TEMP.fullmatch(path.name)
    if m is None:
        return False
    pid = int(m["pid"]) if m["pid"] else None
    if pid == os.getpid():
        return False
    if pid is not None:
        try:
            os.kill(pid, 0)
            return False  # (running: its write may be under way)
        except ProcessLookupError:
            pass
        except OSError:  # (running, another user's)
            return False
    try:
        return time.time() - path.stat().st_mtime > STALE_AFTER_S
    except OSError:
        return False


def _sweep_temps(path: Path, stem: str) -> None:
    """Remove the temp files of ``path`` that killed writers left (each kill left one for good: with a name
    of its own, no later write took it over)."""
    try:
        names = [e.name for e in os.scandir(path.parent) if e.name.startswith(stem + ".")]
    except OSError:
        return
    for n in names:
        p = path.parent / n
        if stale_temp(p):
            p.unlink(missing_ok=True)


@contextmanager
def atomic_path(path: str | os.PathLike, make_parent: bool = False, keep_suffix: bool = False) -> Iterator[Path]:
    """A temporary sibling of ``path`` to write, renamed onto ``path`` when the block ends (readers see
    the old file or the new one, whole); removed if the block or the rename fails. The name is this
    writer's own (``.NAME.PID-RANDOM.tmp``, ``keep_suffix``: ``.tmp.png`` for a writer that reads the
    format from it): two writers of one path (two ``qoq top --watch --out`` of one file) each rename a whole
    file; with one shared name, one renamed the other's half-written file or failed on its vanished one.
    Temp files of ``path`` that killed writers left are removed first."""
    path = Path(path)
    if make_parent:
        path.parent.mkdir(parents=True, exist_ok=True)
    stem = _temp_stem(path.name)
    _sweep_temps(path, stem)
    tmp = path.with_name(f"{stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix if keep_suffix else ''}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json_atomic(path: Path, obj: object, fsync: bool = True, indent: int | None = 2) -> None:
    """Write strict JSON (NaN/Inf as null) via a temp file renamed into place: readers see the old
    or the new file, whole. ``fsync`` flushes it to disk first (power-loss safe; without it, kill -9 safe)."""
    text = strict_dumps(obj, indent=indent, sort_keys=True)
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        f.write(text)
        if fsync:
            f.flush()
            os.fsync(f.fileno())


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory's entries (a file created or renamed in it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_json(path: Path, what: str) -> object:
    """Parse a JSON artefact; unreadable or malformed content is a :class:`CorruptArtefact` naming ``what``."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CorruptArtefact(f"{path}: corrupt {what} ({e})") from e

