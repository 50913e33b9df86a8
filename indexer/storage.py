"""Demo archives on disk: QoQ's zarr store (diffusion_policy ReplayBuffer layout), and ``read_archive`` for
any format (robomimic hdf5, LeRobot and generic ReplayBuffer readers live in :mod:`qoq.indexer.formats`).

Zarr layout::

    data/obs            float32 [N, D]   all episodes concatenated
    data/action         float32 [N, A]
    meta/episode_ends   int64   [E]      exclusive end index of each episode
    meta/trajectory_id  str     [E]
    meta/success        bool    [E]      optional (int8 -1 = unknown)

Writes go to a temporary sibling directory that is renamed into place, so a failed write never
leaves a half-written store behind.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import InvalidInput
from .files import refuse_to_replace
from .formats.robomimic import (demo_order, hdf5_default_keys, hdf5_demos, hdf5_low_dim_keys,  # noqa: F401
                                 lock_hint, read_hdf5, write_hdf5)  # (re-exported: where they lived)
from .swap import swap_in, temp_dir
from .trajectory import Trajectory, validate_all

log = logging.getLogger(__name__)


def _qoq_zarr(path: Path) -> bool:
    import zarr

    try:
        return zarr.open_group(str(path), mode="r").attrs.get("format") == "qoq.replay_buffer"
    except Exception:  # noqa: BLE001 -- not a zarr store at all
        return False


def check_replaceable(path: str | os.PathLike) -> None:
    """``write_zarr`` replaces an existing ``path`` only when QoQ wrote it (attribute format
    ``qoq.replay_buffer``) or it is an empty directory: not a user's folder or dataset; and it writes
    folders, so a name ending in .zip or .hdf5 (a directory named like a zip or hdf5 file) is refused."""
    if Path(path).name.lower().endswith(".zip"):
        raise InvalidInput(f"{path}: QoQ writes a zarr store folder, not a .zip: name it DIR.zarr (zip it afterwards, "
                           "e.g. cd DIR.zarr && zip -r0 ../DIR.zarr.zip ., if it must travel as one file)")
    if Path(path).suffix.lower() in (".hdf5", ".h5"):  # (qoq import x.hdf5 wrote a zarr folder of that name)
        raise InvalidInput(f"{path}: QoQ writes a zarr store folder, not an hdf5 file: name it DIR.zarr (qoq train, "
                           "index build and rank read it as they read robomimic hdf5)")
    refuse_to_replace(path, "zarr store written by QoQ", _qoq_zarr)


def write_zarr(path: str | os.PathLike, trajectories: Sequence[Trajectory], attrs: dict | None = None) -> Path:
    """Write ``trajectories`` as a ReplayBuffer-layout zarr store at ``path`` (replacing it). Contexts of
    cut-out trajectories (``Trajectory.context``) go to ``data/context`` + ``meta/context_ends``."""
    trajectories = list(trajectories)
    validate_all(trajectories)
    from .formats.replay_buffer import recover_store

    path = Path(path)
    recover_store(path)
    check_replaceable(path)
    with temp_dir(path) as tmp:  # (a dead writer's is removed first)
        try:
            _fill(tmp, trajectories, attrs)
            swap_in(tmp, path)  # a kill at any point leaves one store whole (recover_store)
        except BaseException:
            recover_store(path)  # (a rename that failed: the old store back in place at once)
            raise
    return path


def _fill(tmp: Path, trajectories: list[Trajectory], attrs: dict | None) -> None:
    """Write the store's arrays and attributes into the new folder ``tmp``."""
    import zarr

    root = zarr.open_group(str(tmp), mode="w-", zarr_format=3)  # ("w" deletes and re-makes the folder: see swap)
    obs = np.concatenate([t.obs for t in trajectories])
    act = np.concatenate([t.action for t in trajectories])
    ends = np.cumsum([len(t) for t in trajectories]).astype(np.int64)
    data = root.create_group("data")
    meta = root.create_group("meta")
    chunk = max(1, min(len(obs), 65536))
    full = {"write_empty_chunks": True}  # (every chunk on disk: a missing one is then a damaged copy, warned on read)
    data.create_array("obs", data=obs, chunks=(chunk, obs.shape[1]), config=full)
    data.create_array("action", data=act, chunks=(chunk, act.shape[1]), config=full)
    meta.create_array("episode_ends", data=ends)
    ids = meta.create_array("trajectory_id", shape=(len(trajectories),), dtype=str)
    ids[:] = np.array([t.trajectory_id for t in trajectories], dtype=object)
    if any(t.context is not None and len(t.context) for t in trajectories):  # cut-out trajectories
        ctx = [t.obs[:0] if t.context is None else t.context for t in trajectories]  # earlier observations
        both = np.concatenate(ctx)
        data.create_array("context", data=both, chunks=(max(1, min(len(both), 65536)), both.shape[1]), config=full)
        meta.create_array("context_ends", data=np.cumsum([len(c) for c in ctx]).astype(np.int64))
    if any(t.success is not None for t in trajectories):
        succ = np.array([-1 if t.success is None else int(t.success) for t in trajectories], dtype=np.int8)
        meta.create_array("success", data=succ)
    root.attrs.update({"format": "qoq.replay_buffer", "version": 1, **(attrs or {})})


def read_zarr(path: str | os.PathLike) -> list[Trajectory]:
    """Read a ReplayBuffer-layout zarr store (zarr v2 or v3; ``data/obs``, ``data/action``,
    ``meta/episode_ends``; ids default to ``episode_<i>``), contexts of cut-out trajectories included."""
    from .formats.replay_buffer import read_replay_buffer

    return read_replay_buffer(path)


def obs_keys_for(given: Sequence[str] | None, recorded: Sequence[str] | None, what: str,
                 default: str | None = None, archive: str | os.PathLike | None = None) -> list[str] | None:
    """The observation keys to read an archive with, given ``--obs-keys`` and those ``what`` (a
    checkpoint or an index) recorded: keys in another order lay the observation vector out differently
    at the same dim, so scores would be silently wrong. None: each format's default. ``default``: the
    format whose fixed default array ``what`` was made from where it recorded no keys
    (``obs_keys_default``); other keys for an ``archive`` of that format are refused."""
    if recorded is None:
        if default and archive is not None:
            from .formats import DEFAULT_OBS_KEYS, detect

            dflt, fmt = list(DEFAULT_OBS_KEYS.get(default, ())), detect(archive)
            if given and dflt and list(given) != dflt and fmt == default:  # (was scored without a word)
                raise InvalidInput(f"--obs-keys {','.join(given)} differs from {','.join(dflt)}, the {default} "
                                   f"archive's default observation array, which {what} was made with: leave "
                                   "--obs-keys out")
            if dflt and fmt != default:  # (several keys, in any order, were scored without a word: a review)
                from .formats import obs_keys_used

                made = f"{what} was made from a {default} archive's {','.join(dflt)} array, which names no keys"
                if not given and len(obs_keys_used(archive, None, fmt) or ()) > 1:
                    raise InvalidInput(f"{archive} is a {fmt} archive and {made}: which of its keys, in which "
                                       f"order, make that vector cannot be told; pass --obs-keys in that order "
                                       f"(unchecked), or give a {default} archive")
                if given and len(given) > 1:
                    log.warning("%s: %s; --obs-keys %s is taken as its layout unchecked (another order scores "
                                "silently wrong)", archive, made, ",".join(given))
        return list(given) if given else None
    if given and list(given) != list(recorded):
        rec, why = ",".join(recorded), " (in that order)"
        if sorted(given) == sorted(recorded):  # (the same keys: say so, and which order to pass)
            why = ", only in their order (the same keys in another order misalign the columns)"
        raise InvalidInput(f"--obs-keys {','.join(given)} differs from {rec}, the observation keys {what} was made "
                           f"with{why}: pass --obs-keys {rec} or leave --obs-keys out")
    return list(recorded)


def read_archive(path: str | os.PathLike, obs_keys: Sequence[str] | None = None,
                 filter_key: str | None = None) -> list[Trajectory]:
    """Read any supported archive, recognising the format from the path: a robomimic ``.hdf5``
    file, a ReplayBuffer zarr store (v2/v3, ``data/*`` + ``meta/episode_ends``) or a LeRobot
    v2.x/v3.0 folder (``meta/info.json``). ``obs_keys`` names the observation arrays / columns,
    concatenated in order; ``filter_key`` selects a robomimic ``mask/<key>`` or LeRobot split.
    See :mod:`qoq.indexer.formats`."""
    from .formats import read

    return read(path, obs_keys, filter_key)