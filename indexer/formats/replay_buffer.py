"""diffusion_policy ``ReplayBuffer`` zarr stores (zarr v2 or v3, directory or ``.zarr.zip``).

Layout::

    data/<key>          [N, ...]   every episode concatenated (e.g. state, agent_pos, keypoint, action, img)
    meta/episode_ends   int64 [E]  exclusive end of each episode
    meta/trajectory_id  str   [E]  optional (QoQ's own stores), else ids are ``episode_<i>``
    meta/success        int8  [E]  optional (-1 = unknown)
    data/context        [M, D]     optional (QoQ's stores of cut-out trajectories): observations from
    meta/context_ends   int64 [E]  before each episode's cut, its ``Trajectory.context``

The observation vector of a step is ``data/<k>`` for each ``k`` of ``obs_keys`` (flattened per step,
concatenated in order); without ``obs_keys`` it is ``data/obs``. The action is ``data/action``
(or ``data/actions``).
"""
from __future__ import annotations

import logging
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ..errors import CorruptArtefact, InvalidInput
from ..swap import recover_swap
from ..trajectory import Trajectory
from ..values import check_real


def recover_store(path: str | os.PathLike) -> bool:
    """A store whose replacement (``write_zarr``) was killed between its two renames: the one it was replacing
    back in place (True). A kill used to leave a half-deleted store, refused as "not a zarr store" and then
    also refused as an output."""
    return recover_swap(path, is_replay_buffer)


log = logging.getLogger(__name__)


@contextmanager
def _opened(path: Path) -> Iterator[Any]:
    """The store's root group; a ``.zarr.zip``'s file handle is closed on leaving."""
    import zarr

    recover_store(path)
    if not path.exists():
        raise InvalidInput(f"{path}: no such store")
    if path.is_dir() and not is_replay_buffer(path):  # (a wrong folder, not a damaged store)
        raise InvalidInput(f"{path}: not a zarr store (no zarr.json or .zgroup in it)")
    zip_store = None
    try:
        if path.is_file() and path.name.lower().endswith(".zip"):
            from zarr.storage import ZipStore

            zip_store = ZipStore(str(path), mode="r")
            root = zarr.open_group(store=zip_store, mode="r")
        else:
            root = zarr.open_group(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a non-store
        if zip_store is not None:
            _close_quietly(zip_store)  # (a zip that failed to open has no file to close: close() raised over e)
        raise CorruptArtefact(f"{path}: not a readable zarr store ({e})") from e
    try:
        yield root
    finally:
        if zip_store is not None:
            zip_store.close()


def is_replay_buffer(path: Path) -> bool:
    """A zarr directory (v2 ``.zgroup`` or v3 ``zarr.json``) or a ``.zarr.zip`` file."""
    if path.is_file():
        return path.name.lower().endswith(".zarr.zip")
    return path.is_dir() and ((path / "zarr.json").exists() or (path / ".zgroup").exists())


def read_replay_buffer(path: str | os.PathLike, obs_keys: Sequence[str] | None = None) -> list[Trajectory]:
    path = Path(path)
    with _opened(path) as root:
        return _read(root, path, obs_keys)


def _read(root: Any, path: Path, obs_keys: Sequence[str] | None) -> list[Trajectory]:
    for g in ("data", "meta"):
        if g not in root:
            raise InvalidInput(f"{path}: missing group '{g}' (expected the ReplayBuffer layout data/*, meta/episode_ends)")
    data, meta = root["data"], root["meta"]
    if not (hasattr(data, "array_keys") and hasattr(meta, "array_keys")):
        raise InvalidInput(f"{path}: data and meta must be groups (the ReplayBuffer layout data/*, meta/episode_ends)")
    names = sorted(data.array_keys())
    act_key = "action" if "action" in names else "actions" if "actions" in names else None
    if act_key is None:
        raise InvalidInput(f"{path}: no data/action array; data/ has {names}")
    if obs_keys:
        keys = list(obs_keys)
        if "obs" in names and any(k not in names for k in keys) and _imported_as(root) == keys:
            keys = ["obs"]  # qoq import joined exactly these arrays, in this order, into data/obs
    elif "obs" in names:
        keys = ["obs"]
    else:
        cand = [n for n in names if n != act_key]
        raise InvalidInput(f"{path}: no data/obs array; name the observation arrays with --obs-keys "
                           f"(comma-separated, concatenated in order), from {cand}")
    missing = [k for k in keys if k not in names]
    if missing:
        joined = _imported_as(root) if "obs" in names else None
        if joined and sorted(joined) == sorted(keys):  # (the refusal is right; the message said only "lacks")
            j, k = ",".join(joined), ",".join(keys)  # (k may be a checkpoint's or an index's: "pass j" is refused)
            raise InvalidInput(f"{path}: qoq import joined {j} into data/obs in that order; {k} is another order of "
                               f"the same keys (the columns would misalign): import the source again with --obs-keys "
                               f"{k}, or pass --obs-keys {j} where no checkpoint or index records {k}")
        raise InvalidInput(f"{path}: data/ lacks {missing}; has {names}")
    if act_key in keys:
        raise InvalidInput(f"{path}: '{act_key}' cannot be an observation key")
    arrays_of_meta = set(meta.array_keys())
    if "episode_ends" not in arrays_of_meta:
        raise InvalidInput(f"{path}: missing array 'meta/episode_ends'")
    wrong = [k for k in ("trajectory_id", "success") if k in meta and k not in arrays_of_meta]
    if wrong:
        raise InvalidInput(f"{path}: meta/{wrong[0]} must be an array, not a group")
    raw = np.asarray(meta["episode_ends"][...]).reshape(-1)
    if raw.dtype.kind not in "iuf" or (raw.dtype.kind == "f" and not np.array_equal(raw, np.floor(raw))):
        raise InvalidInput(f"{path}: meta/episode_ends must hold whole numbers (row counts), got {raw.dtype} values "
                           f"{raw[:4].tolist()}")  # (10.7 was read as 10)
    ends = raw.astype(np.int64)
    if not len(ends):
        raise InvalidInput(f"{path}: meta/episode_ends is empty: the archive holds no episodes")
    n = int(ends[-1])
    if len(ends) and (ends[0] < 0 or np.any(np.diff(ends) < 0)):
        raise InvalidInput(f"{path}: meta/episode_ends is not a non-decreasing index")
    arrays = {}
    for k in keys + [act_key]:
        arr = data[k]
        if arr.shape[0] != n:
            raise InvalidInput(f"{path}: data/{k} has {arr.shape[0]} rows but meta/episode_ends ends at {n}")
        warn_missing_chunks(arr, f"{path}: data/{k}")
        try:
            values = np.asarray(arr[...])
            check_real(values.dtype, f"{path}: data/{k}")
            arrays[k] = values.astype(np.float32, copy=False).reshape(n, -1)
        except (TypeError, ValueError) as e:
            raise InvalidInput(f"{path}: data/{k} is not numeric ({arr.dtype}: {e})") from e
    obs = np.concatenate([arrays[k] for k in keys], axis=1)
    act = arrays[act_key]
    ids = (_ids(meta["trajectory_id"][...]) if "trajectory_id" in meta
           else [f"episode_{i}" for i in range(len(ends))])
    if len(ids) != len(ends):
        raise InvalidInput(f"{path}: {len(ids)} trajectory ids for {len(ends)} episodes")
    succ = np.asarray(meta["success"][...]).reshape(-1) if "success" in meta else None
    if succ is not None and len(succ) != len(ends):
        raise InvalidInput(f"{path}: {len(succ)} success labels for {len(ends)} episodes")
    if succ is not None:  # (a 2 was read as a success, a 0.5 as a failure, and qoq import rewrote them)
        f = succ.astype(np.float64)
        unknown = np.isnan(f) | (f < 0)  # -1, by convention (NaN and other negatives were read so too)
        odd = np.flatnonzero(~unknown & ~np.isin(f, (0.0, 1.0)))
        if len(odd):
            raise InvalidInput(f"{path}: meta/success of episode {int(odd[0])} is {succ[odd[0]].item()!r}; labels are "
                               "1 (success), 0 (failure) or -1 (unknown)")
        succ = np.where(unknown, -1, f).astype(np.int64)
    # contexts are data/obs rows: they belong to the observation only when it is data/obs itself
    contexts = _contexts(root, path, len(ends), obs.shape[1]) if keys == ["obs"] else [None] * len(ends)
    out, start = [], 0
    for i, end in enumerate(ends.tolist()):
        s = None if succ is None or succ[i] < 0 else bool(succ[i])
        out.append(Trajectory(ids[i], obs[start:end], act[start:end], s, {"episode_index": i}, context=contexts[i]))
        start = end
    return out


def _contexts(root, path: Path, n: int, obs_dim: int) -> list[np.ndarray | None]:
    """Each episode's ``Trajectory.context`` (observations from before it was cut out of a longer one):
    ``data/context`` split at ``meta/context_ends``, as ``write_zarr`` writes them; None without them."""
    if "context" not in set(root["data"].array_keys()) or "context_ends" not in set(root["meta"].array_keys()):
        return [None] * n
    warn_missing_chunks(root["data/context"], f"{path}: data/context")
    ctx = np.asarray(root["data/context"][...], dtype=np.float32)
    ends = np.asarray(root["meta/context_ends"][...], dtype=np.int64).reshape(-1)
    if ctx.ndim != 2 or ctx.shape[1] != obs_dim or len(ends) != n or (n and (ends[-1] != len(ctx) or ends[0] < 0
                                                                            or np.any(np.diff(ends) < 0))):
        raise InvalidInput(f"{path}: data/context {ctx.shape} and meta/context_ends do not fit the {n} episodes "
                           f"(obs dim {obs_dim})")
    return [c if len(c) else None for c in np.split(ctx, ends[:-1])]


def imported_as(path: str | os.PathLike) -> list[str] | None:
    """The keys ``qoq import`` joined into the ``data/obs`` of the store at ``path`` (None: not recorded)."""
    with _opened(Path(path)) as root:
        return _imported_as(root) if "data" in root and "obs" in set(root["data"].array_keys()) else None


def _imported_as(root) -> list[str] | None:
    """The ``--obs-keys`` ``qoq import`` read its source with (recorded in the store's attributes)."""
    try:
        keys = root.attrs.get("obs_keys")
    except Exception:  # noqa: BLE001 -- unreadable attributes: nothing recorded
        return None
    return [str(k) for k in keys] if isinstance(keys, (list, tuple)) else None


def _ids(values) -> list[str]:
    """Trajectory ids as text: a zarr v2 store may hold them as bytes (``|S``), which ``str`` would
    turn into ``"b'demo_0'"``."""
    return [x.decode(errors="replace") if isinstance(x, bytes) else str(x) for x in np.asarray(values).tolist()]


def _close_quietly(store: Any) -> None:
    try:
        store.close()
    except Exception:  # noqa: BLE001 -- the error being raised is the one to tell
        pass


def warn_missing_chunks(arr: Any, where: str) -> None:
    """Warn when chunks of ``arr`` are not on disk: zarr reads them as the fill value (0), which a
    partial copy of a store gives -- as does a writer that left out chunks of all zeros
    (``write_empty_chunks=False``, zarr 3's default; QoQ's own stores write every chunk)."""
    try:
        have, total = arr.nchunks_initialized, arr.nchunks
    except Exception:  # noqa: BLE001 -- a store that cannot list its keys: nothing to tell
        return
    if have < total:
        log.warning("%s: %d of its %d chunks are missing and read as %s (a partial copy? a writer may also leave "
                    "out chunks of all zeros)", where, total - have, total, arr.fill_value)
