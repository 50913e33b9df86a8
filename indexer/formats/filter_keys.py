"""The kept demos of a ranking as a robomimic filter key: ``mask/<key>`` of the source hdf5, the list of
demo names robomimic trains on with ``train.hdf5_filter_key=<key>`` (the layout of robomimic's own
``create_hdf5_filter_key``: a dataset of byte strings).

Only a key QoQ wrote is ever replaced (its dataset carries the attribute ``qoq_written_by``): a split of
the dataset's own (``train``, ``valid``, ``20_percent``) or of its user is refused, as is the split the
ranking was read from. A file with no room to grow is refused before the ranking; the new list is written
under a temporary name at the file's root (by a child process: HDF5 can crash on a failed write), flushed,
then moved over the old one, and read back, so a failure while writing leaves the old list in place."""
from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import InvalidInput
from .robomimic import demo_order, mask_names

log = logging.getLogger(__name__)
MARK = "qoq_written_by"
_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")
TMP_PREFIX = ".qoq-tmp-"
HELD = "another program has it open (a training run, a viewer, a recorder): close it and rerun"


def check_filter_key_out(path: str | os.PathLike, key: str, fmt: str, read_from: str | None = None,
                         warn: bool = True) -> None:
    """Refuse, before any work, what :func:`write_filter_key` would refuse."""
    import h5py

    if fmt != "robomimic":
        raise InvalidInput(f"--filter-key-out writes a robomimic filter key (mask/<key> of an hdf5 file); "
                           f"{path} is a {fmt} archive: use --out or --write-back")
    if not _NAME.fullmatch(key) or len(key) > 200:
        raise InvalidInput(f"--filter-key-out {key!r}: a filter key is a name of letters, digits and _ . + - "
                           "(no '/'), as robomimic's train / valid / 20_percent")
    if key == read_from:
        raise InvalidInput(f"--filter-key-out {key} is the split being ranked (--filter-key): it would replace "
                           "it; choose another name")
    if not os.access(path, os.W_OK):
        raise InvalidInput(f"{path}: not writable, so no filter key can be added to it")
    if warn and os.environ.get("HDF5_USE_FILE_LOCKING", "").upper() == "FALSE":
        log.warning("HDF5_USE_FILE_LOCKING=FALSE: QoQ cannot tell whether another program has %s open; writing a "
                    "filter key while one does (a recorder, a training run) can corrupt the file", path)
    _check_not_held(path)
    _check_room(Path(path))
    try:
        with h5py.File(path, "r") as f:
            mask = f.get("mask")
            if mask is not None and not isinstance(mask, h5py.Group):
                raise InvalidInput(f"{path}: 'mask' is a dataset, not robomimic's group of filter keys")
            old = f.get(f"mask/{key}")
            if old is not None and not (isinstance(old, h5py.Dataset) and MARK in old.attrs):
                raise InvalidInput(f"{path}: mask/{key} exists and QoQ did not write it (a split of the dataset "
                                   "or of its user): choose another --filter-key-out")
    except OSError as e:
        raise InvalidInput(f"{path}: cannot be opened for writing ({e}){_held_hint(e)}") from None


def write_filter_key(path: str | os.PathLike, key: str, demos: Sequence[str],
                     attrs: Mapping[str, str | int | float] = ()) -> Path:
    """Write ``mask/<key>`` = ``demos`` (byte strings, robomimic's layout) into the hdf5 file ``path``,
    with ``attrs`` and the QoQ mark on the dataset; returns ``path``."""

    path = Path(path)
    check_filter_key_out(path, key, "robomimic", warn=False)  # (again: the file may have changed during the ranking)
    names = sorted(demos, key=demo_order)
    if not names:  # (robomimic cannot train on an empty filter key; every score NaN keeps nothing)
        raise InvalidInput(f"{path}: the ranking kept no demo, so no filter key was written")
    _write_in_child(path, key, names, {MARK: "qoq rank", **dict(attrs)})
    return path


def _write_in_child(path: Path, key: str, names: list[str], attrs: dict) -> None:
    """HDF5 writes a file's metadata at flush and close, and a write that fails there (a full disk) raised
    h5py's RuntimeError past the handler, aborted or crashed the process, after the old list was unlinked:
    ``mask/<key>`` was left unreadable (the write-failure hunt). The write runs in a child (its crash is an
    error here, not ours), the new list is flushed before the old one goes, and the result is read back."""
    import json
    import subprocess
    import sys

    code = "import json, sys; from qoq.indexer.formats.filter_keys import _write; _write(**json.loads(sys.stdin.read()))"
    attrs = {k: v.item() if hasattr(v, "item") else v for k, v in attrs.items()}  # (numpy scalars: JSON's)
    job = json.dumps({"path": str(path), "key": key, "names": names, "attrs": attrs})
    # (-P: the working directory is not on the child's path; its own session: a Ctrl-C at the terminal reaches
    #  qoq rank alone, which lets the write finish -- it takes well under a second -- before it stops)
    proc = subprocess.Popen([sys.executable, "-P", "-c", code], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _, err = proc.communicate(job)
    except BaseException:  # (an interrupt: the write goes on to its end, then the interrupt is raised)
        try:
            proc.wait(60)
        finally:
            if proc.poll() is None:
                proc.kill()
        raise
    if proc.returncode == 0 and _reads_back(path, key, names):
        return
    why = (f"mask/{key} does not read back as written" if proc.returncode == 0
           else (err.strip().splitlines() or [""])[-1] if proc.returncode > 0
           else f"the writer died of signal {-proc.returncode}")
    raise InvalidInput(f"{path}: the filter key could not be written ({why}){_held_hint(why)}; {_left(path, key)}")


def _write(path: str, key: str, names: list[str], attrs: dict) -> None:
    """The child's write (see :func:`_write_in_child`); a handled failure is one line on stderr and exit 2."""
    import sys
    import uuid

    import h5py

    # the new list is written at the file's root, out of mask/ (which robomimic's tools list and read, key by
    # key): a write cut short there leaves a link to nothing that HDF5 cannot even delete
    tmp = f"/{TMP_PREFIX}{key}.{uuid.uuid4().hex[:8]}"
    try:
        with h5py.File(path, "a") as f:
            missing = [d for d in names if not isinstance(f.get(f"data/{d}"), h5py.Group)]
            if missing:
                raise InvalidInput(f"data/ lacks the demos {missing[:5]} of the ranking (did the file change?)")
            for stale in [k for k in f.keys() if k.startswith(TMP_PREFIX)]:  # (left by a write that failed)
                try:
                    del f[stale]
                except (KeyError, RuntimeError, OSError):
                    pass
            ds = f.create_dataset(tmp, data=np.array([n.encode() for n in names], dtype="S"))  # (robomimic decodes utf-8)
            for k, v in attrs.items():
                ds.attrs[k] = v
            f.flush()  # (a full disk fails here, the old list still linked)
            if f"mask/{key}" in f:
                del f[f"mask/{key}"]
            f.move(tmp, f"mask/{key}")
            f.flush()
    except (InvalidInput, OSError, RuntimeError, TypeError, ValueError, KeyError) as e:
        # (h5py: TypeError for a name taken by another kind, RuntimeError from a failed flush / close)
        print(" ".join(str(e).split())[:500], file=sys.stderr)
        sys.exit(2)


def _reads_back(path: Path, key: str, names: list[str]) -> bool:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            got = mask_names(f, key)
    except Exception:  # noqa: BLE001 -- unreadable, missing: not written
        return False
    return got == names


def _left(path: Path, key: str) -> str:
    """What the failed write left of ``mask/<key>``."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if f"mask/{key}" not in f:
                return f"there is no mask/{key}"
            n = len(mask_names(f, key))
        return f"mask/{key} is as it was ({n} demos)"
    except Exception as e:  # noqa: BLE001
        return (f"mask/{key} may be damaged ({type(e).__name__}: {' '.join(str(e).split())[:120]}): rerun when the "
                "write can succeed (it replaces the key)")


ROOM = 1 << 20  # bytes a filter key's write may need (the list, its attributes, HDF5's metadata: far less)


def _check_room(path: Path) -> None:
    """Refuse a file with no room to grow (a full disk, a file-size limit) before writing into it: an HDF5 write
    cut short can leave the file's metadata pointing past its end."""
    import shutil

    room = shutil.disk_usage(path.parent).free
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if soft != resource.RLIM_INFINITY:
            room = min(room, soft - path.stat().st_size)
    except (ImportError, OSError, ValueError):
        pass
    if room < ROOM:
        raise InvalidInput(f"{path}: no room to write a filter key into it ({max(room, 0)} bytes left where "
                           f"{ROOM} are asked for: a full disk or a file-size limit); nothing was written")


def _check_not_held(path: str | os.PathLike) -> None:
    """Refuse a file another program has open through HDF5 (which holds an flock on it, shared to read,
    exclusive to write), as the write's own open would fail after the ranking; probed with an flock of our
    own, taken and dropped at once, so the file is not touched."""
    import fcntl

    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise InvalidInput(f"{path}: {HELD}") from None
    except OSError:  # (a file system without flock: HDF5 cannot lock there either; the write will say)
        pass
    finally:
        os.close(fd)


def _held_hint(e: BaseException) -> str:
    """What to do about an hdf5 file another program holds open (h5py says only "unable to lock file")."""
    return f"; {HELD}" if "lock" in str(e).lower() else ""
