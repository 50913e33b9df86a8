"""What a validation index holds, and whether its policy checkpoint is where it says (``qoq index info``): the
answer to "which index is this, and why does it not load?" without loading a policy. Reads the manifest and the
FAISS files' counts; the checkpoint is hashed (as a load would) to tell whether it is the one the index was
built with."""
from __future__ import annotations

import os
from pathlib import Path

from .config import file_digest
from .index import ValidationIndex
from .snapshot import recorded_checkpoint
from .vector_sets import SETS


def index_info(index_dir: str | os.PathLike, check_checkpoint: bool = True) -> dict:
    d = Path(index_dir).absolute()
    index = ValidationIndex.load(d, verify=False)
    meta, feat = index.meta, index.meta.get("featurizer") or {}
    proj = feat.get("projector") or {}
    out: dict = {
        "path": str(d), "config_hash": index.config_hash, "dim": index.dim, "policy": meta.get("policy"),
        "layers": list(feat.get("layers") or ()), "n_params": meta.get("n_params"),
        "proj_dim": proj.get("proj_dim"), "projector_seed": proj.get("seed"), "binning": proj.get("binning"),
        "loss": feat.get("loss_kind"), "history": meta.get("history"), "obs_dim": meta.get("obs_dim"),
        "action_dim": meta.get("action_dim"), "obs_keys": list(meta.get("obs_keys") or ()),
        "search": index.index_config.describe(), "torch": meta.get("torch"),
        "validation": {w: {"trajectories": index.n_trajectories(w), "vectors": index.size(w),
                           "ids": sorted(index.trajectories(w))} for w in SETS},
        "store_snapshot": ({"store_id": meta.get("store_id", ""), "version": meta["store_version"]}
                           if "store_version" in meta else None),
    }
    recorded = meta.get("checkpoint")
    if recorded:
        where = recorded_checkpoint(d, meta)
        ck: dict = {"recorded": recorded, "path": where, "exists": Path(where).exists(), "matches": None}
        want = feat.get("checkpoint_digest")
        if check_checkpoint and ck["exists"] and want:
            ck["matches"] = file_digest(where) == want
        out["checkpoint"] = ck
    return out
