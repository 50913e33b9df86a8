"""robomimic hdf5 files: ``data/demo_N/obs/<key>`` + ``data/demo_N/actions``, demos in numeric order,
``mask/<key>`` filter keys (see :mod:`qoq.indexer.formats.filter_keys` for writing one)."""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..errors import CorruptArtefact, InvalidInput
from ..trajectory import Trajectory
from ..values import check_real, success_label


def read_hdf5(path: str | os.PathLike, obs_keys: Sequence[str] | None = None, filter_key: str | None = None) -> list[Trajectory]:
    """Read a robomimic hdf5 file: ``data/demo_N/obs/<key>`` concatenated in ``obs_keys`` order.

    Without ``obs_keys`` every low-dim (1-D per step) key is used in sorted order. ``filter_key``
    restricts to the demos listed under ``mask/<filter_key>``. Labels come from a demo attribute
    ``success`` when present.
    """
    import h5py

    path = Path(path)
    if not path.exists():
        raise InvalidInput(f"{path}: no such file")
    if path.is_dir():  # (h5py's multi-line "file read failed ... errno = 21" dump)
        raise InvalidInput(f"{path} is a folder, not an hdf5 file (a zarr store or LeRobot folder: --format auto)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise CorruptArtefact(f"{path}: not a readable hdf5 file ({e}){lock_hint(e)}") from e
    with f:
        if not isinstance(f.get("data"), h5py.Group):
            raise InvalidInput(f"{path}: missing group 'data' (robomimic layout data/demo_N/...)")
        demos = hdf5_demos(f, path, filter_key)
        out = []
        keys = list(obs_keys) if obs_keys else None
        widths: list[int] | None = None  # values per step of each key, as in the first demo
        from tqdm import tqdm

        data = f["data"]
        for d in tqdm(demos, desc=f"reading {Path(path).name}", unit="demo", leave=False, disable=len(demos) < 500):
            g = data[d]
            if not isinstance(g, h5py.Group):
                raise InvalidInput(f"{path}: data/{d} is a dataset; robomimic's data/ holds one group per demo")
            og, act = g.get("obs"), g.get("actions")
            if not isinstance(og, h5py.Group) or not isinstance(act, h5py.Dataset):
                lacks = [what for what, ok in (("the group 'obs'", isinstance(og, h5py.Group)),
                                               ("the dataset 'actions'", isinstance(act, h5py.Dataset))) if not ok]
                raise InvalidInput(f"{path}: data/{d} lacks {' and '.join(lacks)} (a robomimic demo holds both)")
            if not obs_keys:  # every low-dimensional key, the same set in every demo (else columns misalign)
                low = hdf5_low_dim_keys(og)
                if not low:
                    raise InvalidInput(f"{path}: data/{d}/obs has no low-dimensional keys (only "
                                       f"{sorted(og.keys())}); name the keys to use with --obs-keys")
                if keys is None:
                    keys, first = low, d
                elif low != keys:
                    raise InvalidInput(f"{path}: data/{d}/obs has low-dimensional keys {low} but data/{first}/obs "
                                       f"has {keys}; name the keys to use with --obs-keys")
            missing = [k for k in keys if k not in og]
            if missing:
                raise InvalidInput(f"{path}: data/{d}/obs lacks keys {missing}; has {sorted(og.keys())}")
            ds = {k: og[k] for k in keys}  # (each looked up once: h5py lookups made a 5000-demo file 50 s)
            groups = [k for k, v in ds.items() if not isinstance(v, h5py.Dataset)]
            if groups:  # (groups of other keys, e.g. camera streams, are fine when not read)
                raise InvalidInput(f"{path}: data/{d}/obs/{groups[0]} is a group; observation keys are datasets")
            scalars = [f"obs/{k}" for k, v in ds.items() if v.ndim == 0] + (["actions"] if act.ndim == 0 else [])
            if scalars:
                raise InvalidInput(f"{path}: data/{d}/{scalars[0]} is a scalar; it needs one row per step")
            n = len(act)
            if n == 0:
                raise InvalidInput(f"{path}: data/{d} is empty (0 steps)")
            short = [f"{k} ({v.shape[0]})" for k, v in ds.items() if v.shape[0] != n]
            if short:
                raise InvalidInput(f"{path}: data/{d}/obs rows differ from its {n} actions: {', '.join(short)}")
            for k, v in ds.items():
                check_real(v.dtype, f"{path}: data/{d}/obs/{k}")
                _check_in_file(v, f, f"{path}: data/{d}/obs/{k}")
            check_real(act.dtype, f"{path}: data/{d}/actions")
            _check_in_file(act, f, f"{path}: data/{d}/actions")
            with np.errstate(over="ignore"):  # (past float32's range: inf, which validation names)
                parts = [np.asarray(v[...], dtype=np.float32).reshape(n, -1) for v in ds.values()]
            if widths is None:
                widths, first_w = [p.shape[1] for p in parts], d
            else:  # the same total with other widths per key would misalign the columns without a word
                for k, w, p in zip(keys, widths, parts):
                    if p.shape[1] != w:
                        raise InvalidInput(f"{path}: data/{d}/obs/{k} has {p.shape[1]} values per step, "
                                           f"data/{first_w}/obs/{k} {w}")
            # (actions flattened per step as the obs keys are, and as the other formats read them: a 1-DoF
            # gripper's [T] actions were refused as not 2-D)
            out.append(Trajectory(d, np.concatenate(parts, axis=1), np.asarray(act[...]).reshape(n, -1),
                                  success_label(g.attrs.get("success"), f"{path}: data/{d} attribute 'success'")))
    return out


def _check_in_file(ds, f, where: str) -> None:
    """A dataset read must hold its data in the archive file itself: h5py follows an external link, a virtual
    dataset or external storage to any file it can open -- a server's RerankArchive, confined to its
    --archive-root, read and scored a file outside it that way (a review). Checked on the datasets read only
    (a walk of the whole file cost twice the read)."""
    if ds.file.filename != f.filename:
        raise InvalidInput(f"{where} is in another file (through an HDF5 external link): QoQ reads each demo from "
                           "the archive file itself")  # (the other file's path unsaid: a server's client may not know it)
    if ds.is_virtual or ds.external:
        raise InvalidInput(f"{where} is a {'virtual' if ds.is_virtual else 'external'} dataset (its data is in "
                           "other files): QoQ reads each demo from the archive file itself")


def lock_hint(e: OSError) -> str:
    """What to do about an hdf5 file another program holds open for writing (a recorder): h5py's error
    says only "unable to lock file"."""
    return ("; another program holds it open for writing: set HDF5_USE_FILE_LOCKING=FALSE to read it anyway"
            if "lock" in str(e).lower() else "")


def demo_order(name: str) -> tuple[int, int, str]:
    """robomimic's demo order, by the number the name ends in (``demo_2`` before ``demo_10``, ``demo_002``
    before ``demo_10``); names without one after those, by length then name."""
    m = re.search(r"\d+$", name)
    return (0, int(m.group()), name) if m else (1, len(name), name)


def mask_names(f, key: str) -> list[str]:
    """The demo names filter key ``mask/<key>`` of an open robomimic file lists (byte strings, robomimic's layout)."""
    return [x.decode() if isinstance(x, bytes) else str(x) for x in np.atleast_1d(f[f"mask/{key}"][...])]


def hdf5_demos(f, path: str | os.PathLike, filter_key: str | None = None) -> list[str]:
    """The demos of an open robomimic file that are read, in order (``demo_2`` before ``demo_10``):
    all of ``data/``, or those ``mask/<filter_key>`` names (every one of them must be in ``data/``)."""
    import h5py

    demos = sorted(f["data"].keys(), key=demo_order)
    if filter_key is not None:
        if not isinstance(f.get(f"mask/{filter_key}"), h5py.Dataset):
            raise InvalidInput(f"{path}: no filter key mask/{filter_key}")
        keep = set(mask_names(f, filter_key))
        names, demos = demos, [d for d in demos if d in keep]
        if not demos:
            raise InvalidInput(f"{path}: mask/{filter_key} names no demo of data/ (it names {sorted(keep)[:5]}; "
                               f"data/ has {names[:5]})")
        absent = sorted(keep - set(names), key=demo_order)
        if absent:  # half a split, without a word, is not the split that was asked for
            raise InvalidInput(f"{path}: mask/{filter_key} names {len(absent)} demos that data/ lacks "
                               f"({', '.join(absent[:5])}{', ...' if len(absent) > 5 else ''})")
    return demos


def hdf5_default_keys(path: str | os.PathLike, filter_key: str | None = None) -> list[str] | None:
    """The observation keys a read without ``obs_keys`` takes (:func:`read_hdf5`: the first demo's
    low-dim keys; every demo read must have the same)."""
    import h5py

    with h5py.File(path, "r") as f:
        demos = hdf5_demos(f, path, filter_key)
        return hdf5_low_dim_keys(f["data"][demos[0]]["obs"]) if demos else None


def hdf5_low_dim_keys(obs) -> list[str]:
    """The keys of a robomimic ``obs`` group read by default: its datasets of 1 or 2 dims (a vector or
    one number per step), sorted."""
    import h5py

    return sorted(k for k, v in obs.items() if isinstance(v, h5py.Dataset) and v.ndim in (1, 2))


def write_hdf5(path: str | os.PathLike, trajectories: Iterable[Trajectory], obs_key: str = "state") -> Path:
    """Write a robomimic-layout hdf5 file (one obs key). Used by tests and the import command."""
    import h5py

    path = Path(path)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for t in trajectories:
            g = data.create_group(t.trajectory_id)
            g.create_dataset(f"obs/{obs_key}", data=t.obs)
            g.create_dataset("actions", data=t.action)
            g.attrs["num_samples"] = len(t)
            if t.success is not None:
                g.attrs["success"] = bool(t.success)
    return path
