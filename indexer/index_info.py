"""What a validation index holds, and whether its policy checkpoint is where it says (``qoq index info``): the
answer to "which index is this, and why does it not load?" without loading a policy or a FAISS file. Read from
the manifest alone, as it lies (nothing is recovered or written: a served store's ``STORE/index`` too); the
checkpoint is hashed, as a load would hash it, to tell whether it is the one the index was built with."""
from __future__ import annotations

import os
from pathlib import Path

from .config import file_digest
from .errors import CorruptArtefact
from .snapshot import CHECKPOINT_FROM_INDEX, read_manifest_as_it_lies, recorded_checkpoint
from .vector_sets import SETS, IndexConfig


def _dict(v: object, what: str, path: Path) -> dict:
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise CorruptArtefact(f"{path}: corrupt index manifest ({what} is not an object)")
    return v


def index_info(index_dir: str | os.PathLike, hashing: bool = True) -> dict:
    """``hashing``: hash the checkpoint and the FAISS files, as a load would, to tell whether each is the one the
    manifest records (False: nothing is read past the manifest)."""
    d = Path(index_dir).absolute()
    m = read_manifest_as_it_lies(d)
    where = d / "index.json"
    meta = _dict(m.get("meta"), "meta", where)
    feat = _dict(meta.get("featurizer"), "meta.featurizer", where)
    proj = _dict(feat.get("projector"), "meta.featurizer.projector", where)
    sets = _dict(m.get("sets"), "sets", where)
    layers = feat.get("layers") or []
    if not isinstance(layers, list) or not all(isinstance(x, str) for x in layers):
        raise CorruptArtefact(f"{where}: corrupt index manifest (the layers are not a list of names)")
    try:
        search = IndexConfig.from_dict(m.get("index_config")).describe()
        validation = {}
        for w in SETS:
            rows = _dict(sets.get(w), f"sets.{w}", where).get("rows") or []
            ids = sorted({str(r[1]) for r in rows})
            validation[w] = {"trajectories": len(ids), "vectors": len(rows), "ids": ids}
    except (TypeError, ValueError, IndexError, KeyError) as e:
        raise CorruptArtefact(f"{where}: corrupt index manifest ({e})") from e
    out: dict = {
        "path": str(d), "format": m.get("format"), "config_hash": m.get("config_hash"), "dim": m.get("dim"),
        "policy": meta.get("policy"), "layers": layers, "n_params": meta.get("n_params"),
        "proj_dim": proj.get("proj_dim"), "projector_seed": proj.get("seed"),
        "binning": proj.get("binning", "unpadded") if proj else None,  # (not written for the first binning)
        "loss": feat.get("loss_kind"), "history": meta.get("history"), "obs_dim": meta.get("obs_dim"),
        "action_dim": meta.get("action_dim"), "obs_keys": list(meta.get("obs_keys") or ()),
        "search": search, "torch": meta.get("torch"), "validation": validation,
        "store_snapshot": ({"store_id": meta.get("store_id", ""), "version": meta["store_version"]}
                           if "store_version" in meta else None),
    }
    recorded = meta.get("checkpoint")
    if isinstance(recorded, str) and recorded:
        want = feat.get("checkpoint_digest")
        beside = meta.get(CHECKPOINT_FROM_INDEX)
        if hashing:  # (as a load decides: the recorded one, or one beside the index of the index's digest)
            path = recorded_checkpoint(d, meta)
        else:  # (no hashing: the recorded one if it is there, else where it would lie beside the index)
            path = recorded
            if not Path(recorded).exists() and isinstance(beside, str) and beside:
                path = os.path.normpath(d / beside)
        ck: dict = {"recorded": recorded, "path": str(path), "exists": Path(path).exists(), "matches": None}
        if hashing and ck["exists"] and want:
            ck["matches"] = file_digest(path) == want
        out["checkpoint"] = ck
    files = m.get("files")
    out["files"] = None  # (not hashed, or a manifest from before it recorded them)
    if hashing and isinstance(files, dict):
        out["files"] = {n: _file_state(d / n, want) for n, want in sorted(files.items())}
    return out


def _file_state(path: Path, want: object) -> str:
    """``ok``, ``missing`` or ``damaged`` (its sha256 is not the manifest's: the index refuses to load)."""
    if not path.is_file():
        return "missing"
    return "ok" if file_digest(path) == want else "damaged"
