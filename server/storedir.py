"""The folder of a pair store: which folders may hold one, and the one-server-per-store lock."""
from __future__ import annotations

import os
import re
from pathlib import Path

from qoq.indexer.errors import InvalidInput

from .exceptions import StoreInUse
from .fdio import HeldLock, lock_exclusive

STATE = "state.json"


def free_bytes(path: str | os.PathLike) -> int:
    """Free bytes on the file system of ``path`` (0: not known, e.g. the store's folder gone: said elsewhere)."""
    import shutil

    try:
        return shutil.disk_usage(path).free
    except OSError:
        return 0


def folder_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (0 when it is not there)."""
    if path.is_file():
        return path.stat().st_size
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except FileNotFoundError:  # (removed meanwhile: a served store's log segment)
                pass
    return total


def is_pair_store(directory: Path) -> bool:
    """A folder a pair store may live in: one (``state.json``), or one that died before its first commit
    (only the lock, the zarr group, index snapshots, log segments, contexts, idle times), or an empty one."""
    if (directory / STATE).exists():
        return _store_state(directory / STATE)
    return all(n in ("lock", "pairs.zarr") or n.startswith((".", "wal.")) or (n == "index" and _store_snapshot(directory / n))
               or (n == "contexts" and _store_contexts(directory / n))
               or (n == "activity.json" and _store_activity(directory / n)) for n in os.listdir(directory))


def _store_activity(path: Path) -> bool:
    """A store's activity.json (server/activity.py; left beside a store whose state.json was lost), not a user's
    file of that common name."""
    import json

    from .activity import FORMAT

    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == FORMAT


def _store_contexts(path: Path) -> bool:
    from .contexts import NAME

    return path.is_dir() and all(NAME.fullmatch(n) for n in os.listdir(path))


def _store_state(path: Path) -> bool:
    """A store's state.json, or one too damaged to tell (the open says it is corrupt); not another tool's
    JSON (a folder holding one was locked -- a ``lock`` file left in it -- before it was refused)."""
    import json

    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return True
    return not isinstance(state, dict) or str(state.get("format", "")).startswith("qoq.pair_store/")


def _store_snapshot(index_dir: Path) -> bool:
    """An index snapshot a store wrote (its meta carries ``store_version``), not a user's index: with
    ``--store`` the folder above ``--index``, the store would take that index for its own and rewrite it."""
    import json

    try:
        meta = json.loads((index_dir / "index.json").read_text()).get("meta") or {}
    except (OSError, ValueError, AttributeError):
        return False
    return isinstance(meta, dict) and "store_version" in meta


def inside_a_store(path: Path) -> Path | None:
    """The pair store ``path`` is, or lies in (a folder holding a readable store ``state.json``), or None."""
    import json

    path = Path(os.path.abspath(path))  # (``..`` resolved as the shell would: ``--out ../ix`` from inside a store)
    for d in (path, *path.parents):
        try:
            state = json.loads((d / STATE).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(state, dict) and str(state.get("format", "")).startswith("qoq.pair_store/"):
            return d
    return None


def refuse_foreign(directory: Path) -> None:
    """``--store`` must not be a user's folder, a dataset or an index: the store writes into it, and whoever
    owns that folder may later replace it whole (``qoq index build --out`` did, store included)."""
    if directory.exists() and not directory.is_dir():
        raise InvalidInput(f"{directory} is a file, not a pair store (a directory)")
    if directory.is_dir() and not is_pair_store(directory):
        raise InvalidInput(f"{directory} exists and is not a QoQ pair store: refusing to write into it; choose "
                           "another --store (a new or empty folder)")


def refuse_inside(store: Path, index_dir: Path, checkpoint: Path) -> None:
    """``--store`` inside ``--index`` (rebuilding the index replaces its folder, the store with it) or inside
    a checkpoint folder (the store's files change the folder's digest: the index no longer loads)."""
    s = store.resolve()
    for what, p in (("the index", index_dir), ("the policy checkpoint folder", checkpoint)):
        if p.is_dir() and s.is_relative_to(p.resolve()):
            raise InvalidInput(f"--store {store} is inside {what} {p}: choose a --store outside it")


def lock_store(directory: Path) -> int:
    """An exclusive lock on ``directory/lock`` (released when its descriptor closes, also by kill -9):
    a second server on the same store would replay and delete the first one's live log segment."""
    try:
        return lock_exclusive(directory / "lock")
    except HeldLock as e:
        raise StoreInUse(f"{directory}: the pair store is open in another process"
                         f"{f' (pid {e.pid})' if e.pid else ''}; one server per store") from None


_PARTIAL = re.compile(r"\.[0-9a-f]{32}\.partial$")


def sweep_partial_writes(zarr_dir: Path) -> int:
    """Remove the temporary files zarr writes a chunk or metadata file into before renaming it into place
    (``<key>.<uuid hex>.partial``): a kill during a fold left them for good. Call only under the store's lock
    (no writer is alive then). Returns how many went."""
    n = 0
    if not zarr_dir.is_dir():
        return 0
    for root, _dirs, files in os.walk(zarr_dir):
        for f in files:
            if _PARTIAL.search(f):
                try:
                    os.unlink(os.path.join(root, f))
                    n += 1
                except FileNotFoundError:
                    pass
    return n
