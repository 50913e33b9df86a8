"""Read demo archives on a station without torch or qoq.indexer: the ReplayBuffer-layout zarr store
(data/obs or the ``obs_keys`` arrays, data/action, meta/episode_ends, meta/trajectory_id) and robomimic hdf5.

The checks are those of ``qoq rank``'s readers (qoq.indexer.storage), in numpy alone: an archive
that would be misread (misaligned keys, rows that do not match, empty or repeated episodes) is an
:class:`ArchiveError` naming what is wrong, before anything is streamed."""
from __future__ import annotations

import logging
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from qoq.proto.ids import id_problem

Demo = tuple[str, np.ndarray, np.ndarray]


class ArchiveError(ValueError):
    """The archive exists but is not a consistent demo store."""


class ObsKeysError(ArchiveError):
    """The observation arrays to read are missing or ambiguous: name them (``--obs-keys``)."""


class ObsValuesError(ObsKeysError):
    """The observation arrays read hold what QoQ cannot take (strings, NaN, rows or widths that do not match):
    other keys -- those the server's index records -- may not."""


def _real(values: Any, where: str, error: type[ArchiveError] = ArchiveError) -> np.ndarray:
    """float32 of real numbers; complex (numpy would keep the real part), records and strings refused."""
    a = np.asarray(values)
    if a.dtype.kind not in "biuf":
        raise error(f"{where} holds values of dtype {a.dtype}; observations and actions must be real numbers")
    with np.errstate(over="ignore"):  # (past float32's range: inf, named by _checked)
        return a.astype(np.float32, copy=False)


def read_demos(path: str | Path, obs_keys: Sequence[str] | None = None, filter_key: str | None = None) -> list[Demo]:
    """The demos of a zarr store or robomimic hdf5 (``filter_key``: its ``mask/<key>`` split), checked."""
    path = Path(path)
    if obs_keys and len(set(obs_keys)) != len(obs_keys):
        twice = sorted({k for k in obs_keys if list(obs_keys).count(k) > 1})
        raise ObsKeysError(f"{path}: obs keys {','.join(obs_keys)} name {', '.join(twice)} twice")
    if path.suffix.lower() in (".hdf5", ".h5"):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        demos = _hdf5(path, obs_keys, filter_key)
    elif path.is_dir() and (path / "meta" / "info.json").is_file():
        raise ArchiveError(f"{path}: a LeRobot dataset: convert it first with qoq import {path} OUT.zarr "
                           "(with --filter-key for a split), then stream OUT.zarr")
    elif path.is_dir() or (path.is_file() and path.name.lower().endswith(".zarr.zip")):
        if filter_key is not None:
            raise ArchiveError(f"{path}: --filter-key applies to robomimic hdf5 (mask/<key>) archives, not zarr "
                               "stores")
        demos = _zarr(path, obs_keys)
    else:
        raise FileNotFoundError(f"{path}: not a zarr store (a directory or .zarr.zip) or .hdf5 file")
    return _checked(path, demos)


def check_ids(path: str | Path, ids: Sequence[str], what: str = "trajectory id") -> None:
    """Every id as the server takes it (qoq.proto.ids), before any demo is streamed."""
    for tid in ids:
        problem = id_problem(tid, f"{what} {tid[:40]!r}" if tid else what)
        if problem:
            raise ArchiveError(f"{path}: {problem}; the server refuses it")


def contexts(path: str | Path, obs_keys: Sequence[str] | None = None, last: int = 0) -> dict[str, np.ndarray]:
    """The demos of a zarr store that were cut from longer recordings: id -> the last ``last`` (0: all)
    observations before its step 0 (``[C, D]`` float32; ``data/context`` split at ``meta/context_ends``, as
    ``qoq eval make-paired`` and ``qoq import`` write them), which a stream sends with the demo's step 0
    (``Pair.context``) as ``qoq rank`` builds the first windows of a policy with history from them. Empty for an
    hdf5 file, a store without them, or other ``obs_keys`` than ``data/obs``. Malformed ones are an
    :class:`ArchiveError`, as ``qoq rank`` refuses them."""
    path = Path(path)
    if not (path.is_dir() or (path.is_file() and path.name.lower().endswith(".zarr.zip"))):
        return {}  # (an hdf5 file)
    with _opened(path) as root:
        try:
            spans = _context_ends(root, path, obs_keys)
            rows = root["data"]["context"] if spans else None
            return {tid: _real(rows[max(lo, hi - last) if last else lo:hi], f"{path}: data/context of {tid!r}")
                    for tid, (lo, hi) in spans.items()}
        except ArchiveError:
            raise
        except Exception as e:  # noqa: BLE001 -- read_demos read the store: what fails here is the context
            raise ArchiveError(f"{path}: cannot read data/context and meta/context_ends "
                               f"({type(e).__name__}: {e})") from None


def _obs_keys(root: Any, data: Any, obs_keys: Sequence[str] | None) -> list[str]:
    """The arrays of ``data/`` read as the observation: ``obs_keys``, ``data/obs`` when qoq import joined
    exactly those into it (in that order), or ``data/obs`` without them."""
    keys = list(obs_keys) if obs_keys else ["obs"]
    imported = root.attrs.get("obs_keys") if hasattr(root, "attrs") else None
    if "obs" in data and any(k not in data for k in keys) and isinstance(imported, (list, tuple)) \
            and [str(k) for k in imported] == keys:
        keys = ["obs"]  # qoq import joined exactly these arrays, in this order, into data/obs
    return keys


def _context_ends(root: Any, path: Path, obs_keys: Sequence[str] | None) -> dict[str, tuple[int, int]]:
    data, meta = root["data"], root["meta"]
    if _obs_keys(root, data, obs_keys) != ["obs"]:  # (contexts are data/obs rows, as in qoq rank's reader)
        return {}
    if "context" not in set(data.array_keys()) or "context_ends" not in set(meta.array_keys()):
        return {}
    ctx, obs = data["context"], data["obs"]
    ends = np.asarray(meta["context_ends"][...]).reshape(-1).astype(np.int64)
    n = int(np.prod(meta["episode_ends"].shape))
    width = int(np.prod(obs.shape[1:]))
    if len(ctx.shape) != 2 or ctx.shape[1] != width or len(ends) != n or (n and (ends[-1] != ctx.shape[0] or ends[0] < 0
                                                                               or np.any(np.diff(ends) < 0))):
        raise ArchiveError(f"{path}: data/context {tuple(ctx.shape)} and meta/context_ends do not fit the {n} "
                           f"episodes (obs dim {width})")
    ids = ([x.decode(errors="replace") if isinstance(x, bytes) else str(x)
            for x in np.asarray(meta["trajectory_id"][...]).tolist()] if "trajectory_id" in meta
           else [f"episode_{i}" for i in range(n)])
    starts = np.r_[0, ends[:-1]]
    return {i: (int(lo), int(hi)) for i, lo, hi in zip(ids, starts.tolist(), ends.tolist()) if hi > lo}


def _checked(path: Path, demos: list[Demo]) -> list[Demo]:
    if not demos:
        raise ArchiveError(f"{path}: the archive holds no demos")
    seen: set[str] = set()
    check_ids(path, [d[0] for d in demos])
    for tid, obs, act in demos:
        if tid in seen:
            raise ArchiveError(f"{path}: trajectory id {tid!r} appears twice (its pairs would be taken as repeats)")
        seen.add(tid)
        if not len(obs):
            raise ArchiveError(f"{path}: demo {tid!r} is empty (0 steps)")
        if not obs.shape[1] or not act.shape[1]:  # (as Trajectory.validate on the server)
            raise ArchiveError(f"{path}: demo {tid!r}: obs dim {obs.shape[1]}, action dim {act.shape[1]}: each step "
                               "needs at least one observation and one action value")
        for what, values, error in (("observations", obs, ObsValuesError), ("actions", act, ArchiveError)):
            if not np.isfinite(values).all():
                raise error(f"{path}: demo {tid!r} has NaN/Inf {what} (or values past float32's range, 3.4e38)")
    return demos


def _zarr(path: Path, obs_keys: Sequence[str] | None = None) -> list[Demo]:
    with _opened(path) as root:
        return _zarr_demos(root, path, obs_keys)


@contextmanager
def _opened(path: Path) -> Iterator[Any]:
    """The root group of a zarr store directory or ``.zarr.zip``, read-only (a zip's file closed after)."""
    import zarr

    zip_store = None
    try:
        if path.is_file():  # a .zarr.zip
            from zarr.storage import ZipStore

            zip_store = ZipStore(str(path), mode="r")
            root = zarr.open_group(store=zip_store, mode="r")
        else:
            root = zarr.open_group(str(path), mode="r")
    except Exception as e:  # noqa: BLE001 -- any unreadable metadata
        if zip_store is not None:
            _close_quietly(zip_store)  # (a zip that failed to open has no file to close: close() raised over e)
        raise ArchiveError(f"{path}: not a readable zarr store ({e})") from None
    try:
        yield root
    finally:  # (a .zarr.zip's file handle)
        if zip_store is not None:
            zip_store.close()


def _zarr_demos(root: Any, path: Path, obs_keys: Sequence[str] | None) -> list[Demo]:
    if "data" not in root or "meta" not in root:
        raise ArchiveError(f"{path}: not a ReplayBuffer-layout store (needs data/obs, data/action, meta/episode_ends)")
    data, meta = root["data"], root["meta"]
    akey = "action" if "action" in set(data.array_keys()) else "actions"  # (as qoq rank's: a group named
    keys = _obs_keys(root, data, obs_keys)                                #  action is not the actions)
    if akey not in set(data.array_keys()) or "episode_ends" not in meta:
        raise ArchiveError(f"{path}: needs data/action and meta/episode_ends; has data/{sorted(data.keys())} "
                           f"meta/{sorted(meta.keys())}")
    if any(k not in data for k in keys):
        raise ObsKeysError(f"{path}: no data/{', data/'.join(k for k in keys if k not in data)}; data/ has "
                           f"{sorted(data.keys())}: name the observation arrays with --obs-keys")
    if akey in keys:
        raise ArchiveError(f"{path}: '{akey}' cannot be an observation key")
    for k in keys + [akey]:
        _warn_missing_chunks(data[k], f"{path}: data/{k}")
    if int(np.prod(meta["episode_ends"].shape)) == 0:  # (before the reads: "cannot reshape array of size 0")
        raise ArchiveError(f"{path}: meta/episode_ends is empty: the archive holds no episodes")
    try:
        parts = [_real(data[k][...], f"{path}: data/{k}", ObsValuesError) for k in keys]
        if len({len(p) for p in parts}) > 1:
            raise ObsValuesError(f"{path}: data/{', data/'.join(keys)} differ in rows ({[len(p) for p in parts]})")
        obs = np.concatenate([p.reshape(len(p), -1) for p in parts], axis=1)
        act = _real(data[akey][...], f"{path}: data/{akey}")
        raw = np.asarray(meta["episode_ends"][...]).reshape(-1)
        if raw.dtype.kind not in "iuf" or (raw.dtype.kind == "f" and not np.array_equal(raw, np.floor(raw))):
            raise ArchiveError(f"{path}: meta/episode_ends must hold whole numbers (row counts), got {raw.dtype} "
                               f"values {raw[:4].tolist()}")
        ends = raw.astype(np.int64)
        ids = ([x.decode(errors="replace") if isinstance(x, bytes) else str(x)  # (a zarr v2 store's |S ids)
                for x in np.asarray(meta["trajectory_id"][...]).tolist()] if "trajectory_id" in meta else None)
    except ArchiveError:
        raise
    except Exception as e:  # noqa: BLE001 -- not numeric, or a chunk that does not decode
        raise ArchiveError(f"{path}: cannot read data/{'+'.join(keys)}, data/{akey}, meta/episode_ends and meta/trajectory_id "
                           f"({type(e).__name__}: {e})") from None
    if not len(ends):
        raise ArchiveError(f"{path}: meta/episode_ends is empty: the archive holds no episodes")
    if ends[0] < 0 or np.any(np.diff(ends) < 0):
        raise ArchiveError(f"{path}: meta/episode_ends is not a non-decreasing index")
    ids = ids if ids is not None else [f"episode_{i}" for i in range(len(ends))]
    if len(ids) != len(ends) or ends[-1] != len(obs) or len(obs) != len(act):
        raise ArchiveError(f"{path}: inconsistent store ({len(ids)} ids, {len(ends)} episodes ending at {ends[-1]}, "
                           f"{len(obs)} observations, {len(act)} actions)")
    obs, act = obs.reshape(len(obs), -1), act.reshape(len(act), -1)
    starts = np.r_[0, ends[:-1]]
    return [(i, obs[s:e], act[s:e]) for i, s, e in zip(ids, starts.tolist(), ends.tolist())]


def _hdf5(path: Path, obs_keys: Sequence[str] | None, filter_key: str | None = None) -> list[Demo]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ArchiveError(f"{path}: not a readable hdf5 file ({e}){_lock_hint(e)}") from None
    out = []
    keys = list(obs_keys) if obs_keys else None
    widths: list[int] | None = None
    with f:
        data = f.get("data")
        if not isinstance(data, h5py.Group):
            raise ArchiveError(f"{path}: missing group 'data' (robomimic layout data/demo_N/...)")
        for d in _hdf5_demos(f, path, filter_key):
            g = data[d]
            og, act = (g.get("obs"), g.get("actions")) if isinstance(g, h5py.Group) else (None, None)
            if og is None or act is None:
                raise ArchiveError(f"{path}: data/{d} lacks 'obs' or 'actions'")
            if not isinstance(og, h5py.Group):
                raise ArchiveError(f"{path}: data/{d}/obs is a dataset; robomimic's obs is a group of keys")
            if not obs_keys:  # every low-dimensional key, the same set in every demo (as qoq.indexer.storage's)
                low = sorted(k for k, v in og.items() if isinstance(v, h5py.Dataset) and v.ndim in (1, 2))
                if not low:
                    raise ObsKeysError(f"{path}: data/{d}/obs has no low-dimensional keys; name keys with --obs-keys")
                if keys is None:
                    keys, first = low, d
                elif low != keys:
                    raise ObsKeysError(f"{path}: data/{d}/obs has low-dimensional keys {low} but data/{first}/obs "
                                       f"has {keys}; name the keys to use with --obs-keys")
            ds = {k: og.get(k) for k in keys}  # (each looked up once: h5py lookups are slow)
            missing = [k for k, v in ds.items() if v is None]
            if missing:
                raise ObsKeysError(f"{path}: data/{d}/obs lacks keys {missing}; has {sorted(og.keys())}")
            arrays = {f"obs/{k}": v for k, v in ds.items()} | {"actions": act}
            bad = [k for k, v in arrays.items() if not isinstance(v, h5py.Dataset) or v.ndim == 0]
            if bad:
                raise (ObsValuesError if bad[0].startswith("obs/") else ArchiveError)(
                    f"{path}: data/{d}/{bad[0]} is not an array with a row per step")
            for k, v in arrays.items():
                _check_in_file(v, f, f"{path}: data/{d}/{k}", ObsValuesError if k.startswith("obs/") else ArchiveError)
            n = act.shape[0]
            if not n:
                raise ArchiveError(f"{path}: data/{d} has no steps (0 actions)")
            short = [f"{k} ({v.shape[0]})" for k, v in ds.items() if v.shape[0] != n]
            if short:
                raise ObsValuesError(f"{path}: data/{d}/obs rows differ from its {n} actions: {', '.join(short)}")
            parts = [_real(v[...], f"{path}: data/{d}/obs/{k}", ObsValuesError).reshape(n, -1) for k, v in ds.items()]
            if widths is None:
                widths, first_w = [q.shape[1] for q in parts], d
            else:  # the same total with other widths per key would misalign the columns (qoq rank refuses it)
                for k, w, q in zip(keys, widths, parts):
                    if q.shape[1] != w:
                        raise ObsValuesError(f"{path}: data/{d}/obs/{k} has {q.shape[1]} values per step, "
                                           f"data/{first_w}/obs/{k} {w}")
            out.append((d, np.concatenate(parts, axis=1), _real(act[...], f"{path}: data/{d}/actions").reshape(n, -1)))
    return out


def _hdf5_demos(f: Any, path: Path, filter_key: str | None) -> list[str]:
    """As qoq.indexer.formats.robomimic.hdf5_demos: all of ``data/`` in robomimic's order, or the demos
    ``mask/<filter_key>`` names (each of them in ``data/``)."""
    import h5py

    demos = sorted(f["data"].keys(), key=demo_order)
    if filter_key is None:
        return demos
    if not isinstance(f.get(f"mask/{filter_key}"), h5py.Dataset):
        raise ArchiveError(f"{path}: no filter key mask/{filter_key}")
    keep = {x.decode() if isinstance(x, bytes) else str(x) for x in np.atleast_1d(f[f"mask/{filter_key}"][...])}
    names, demos = demos, [d for d in demos if d in keep]
    if not demos:
        raise ArchiveError(f"{path}: mask/{filter_key} names no demo of data/ (it names {sorted(keep)[:5]}; "
                           f"data/ has {names[:5]})")
    absent = sorted(keep - set(names), key=demo_order)
    if absent:
        raise ArchiveError(f"{path}: mask/{filter_key} names {len(absent)} demos that data/ lacks "
                           f"({', '.join(absent[:5])}{', ...' if len(absent) > 5 else ''})")
    return demos


def _check_in_file(ds: Any, f: Any, where: str, error: type[ArchiveError] = ArchiveError) -> None:
    """As qoq.indexer.formats.robomimic's: a dataset's data must be in the archive file itself (h5py follows
    an external link, a virtual dataset or external storage to any file it can open)."""
    if ds.file.filename != f.filename:
        raise error(f"{where} is in another file (through an HDF5 external link): QoQ reads each demo from "
                    "the archive file itself")
    if ds.is_virtual or ds.external:
        raise error(f"{where} is a {'virtual' if ds.is_virtual else 'external'} dataset (its data is in "
                    "other files): QoQ reads each demo from the archive file itself")


def _close_quietly(store: Any) -> None:
    try:
        store.close()
    except Exception:  # noqa: BLE001 -- the error being raised is the one to tell
        pass


def _warn_missing_chunks(arr: Any, where: str) -> None:
    """As qoq.indexer.formats.replay_buffer.warn_missing_chunks (which a station may not import)."""
    try:
        have, total = arr.nchunks_initialized, arr.nchunks
    except Exception:  # noqa: BLE001 -- a store that cannot list its keys: nothing to tell
        return
    if have < total:
        logging.getLogger(__name__).warning(
            "%s: %d of its %d chunks are missing and read as %s (a partial copy? a writer may also leave out chunks "
            "of all zeros)", where, total - have, total, arr.fill_value)


def demo_order(name: str) -> tuple[int, int, str]:
    """robomimic's demo order, by the number the name ends in (``demo_2`` before ``demo_10``, ``demo_002``
    before ``demo_10``); names without one after those, by length then name."""
    m = re.search(r"\d+$", name)
    return (0, int(m.group()), name) if m else (1, len(name), name)


def _lock_hint(e: OSError) -> str:
    """As qoq.indexer.formats.robomimic.lock_hint."""
    return ("; another program holds it open for writing: set HDF5_USE_FILE_LOCKING=FALSE to read it anyway"
            if "lock" in str(e).lower() else "")
