"""Read demo archives on a station without torch or qoq.indexer: the ReplayBuffer-layout zarr store
(data/obs, data/action, meta/episode_ends, meta/trajectory_id) and robomimic hdf5."""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

Demo = tuple[str, np.ndarray, np.ndarray]


class ArchiveError(ValueError):
    """The archive exists but is not a consistent demo store."""


def read_demos(path: str | Path, obs_keys: Sequence[str] | None = None) -> list[Demo]:
    path = Path(path)
    if path.suffix in (".hdf5", ".h5"):
        return _hdf5(path, obs_keys)
    if path.is_dir():
        return _zarr(path)
    raise FileNotFoundError(f"{path}: not a zarr store directory or .hdf5 file")


def _zarr(path: Path) -> list[Demo]:
    import zarr

    root = zarr.open_group(str(path), mode="r")
    obs = np.asarray(root["data/obs"][...], np.float32)
    act = np.asarray(root["data/action" if "action" in root["data"] else "data/actions"][...], np.float32)
    obs, act = obs.reshape(len(obs), -1), act.reshape(len(act), -1)
    ends = np.asarray(root["meta/episode_ends"][...], np.int64)
    meta = root["meta"]
    ids = ([str(x) for x in np.asarray(meta["trajectory_id"][...]).tolist()] if "trajectory_id" in meta
           else [f"episode_{i}" for i in range(len(ends))])
    if len(ids) != len(ends) or (len(ends) and ends[-1] != len(obs)) or len(obs) != len(act):
        raise ArchiveError(f"{path}: inconsistent store ({len(ids)} ids, {len(ends)} episodes, "
                         f"{len(obs)} observations, {len(act)} actions)")
    starts = np.r_[0, ends[:-1]]
    return [(i, obs[s:e], act[s:e]) for i, s, e in zip(ids, starts.tolist(), ends.tolist())]


def _hdf5(path: Path, obs_keys: Sequence[str] | None) -> list[Demo]:
    import h5py

    out = []
    with h5py.File(path, "r") as f:
        for d in sorted(f["data"].keys(), key=lambda k: (len(k), k)):
            g = f["data"][d]
            keys = list(obs_keys) if obs_keys else sorted(k for k in g["obs"].keys() if g["obs"][k].ndim <= 2)
            n = len(g["actions"])
            o = np.concatenate([np.asarray(g["obs"][k][...], np.float32).reshape(n, -1) for k in keys], axis=1)
            out.append((d, o, np.asarray(g["actions"][...], np.float32)))
    return out
