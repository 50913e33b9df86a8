"""Index snapshots on disk: a directory with ``index.json`` (the manifest: format, dim, config hash,
meta, the (trajectory id, step) row of every vector id) and one FAISS file per validation set (plus
its IVF/HNSW accelerator when built). ``save`` writes a temp directory, fsyncs it and renames it into
place; a crash between its two renames is undone by ``recover``; ``load`` checks the manifest
against the FAISS files (their sha256, counts, dims, vector ids) and calls anything that disagrees corrupt."""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import faiss
import numpy as np

from .config import file_digest
from .errors import ConfigMismatch, CorruptArtefact, InvalidInput
from .files import fsync_dir, read_json, refuse_to_replace
from .swap import recover_swap, swap_in, temp_dir
from .vector_sets import SETS, IndexConfig, VectorSet

if TYPE_CHECKING:
    from .index import ValidationIndex

MANIFEST = "index.json"
log = logging.getLogger(__name__)
FORMAT = "qoq.index/1"


def check_replaceable(path: str | os.PathLike) -> None:
    """An existing ``path`` may be replaced by an index snapshot only when it is a QoQ index (its
    manifest says so) or an empty directory."""
    refuse_to_replace(path, "QoQ index", _qoq_index)


def _qoq_index(path: Path) -> bool:
    try:
        return json.loads((path / MANIFEST).read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _fsync_dir(directory: Path) -> None:
    """Flush every file of ``directory`` and the directory itself to disk before it is renamed into place."""
    for f in directory.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    fsync_dir(directory)


def _write_index(idx: faiss.Index, path: Path) -> None:
    """``faiss.write_index`` through a Python file: FAISS's own writer ignores a failed flush when it closes the
    file, so a full disk left a cut ``.faiss`` that was hashed into the manifest and swapped in (an acknowledged
    AddValidation, then a store that would not open). Here any failed write raises ``OSError``."""
    with open(path, "wb") as f:
        faiss.write_index(idx, faiss.PyCallbackIOWriter(f.write))


def save(index: "ValidationIndex", directory: str | os.PathLike) -> Path:
    """Write the snapshot to ``directory`` atomically, replacing a QoQ index there (never anything else)."""
    directory = Path(directory)
    check_replaceable(directory)
    with temp_dir(directory) as tmp:  # (a dead writer's is removed first)
        with index.lock.read():
            manifest = {"format": FORMAT, "dim": index.dim, "config_hash": index.config_hash,
                        "next_id": index._next_id, "meta": _with_relative_checkpoint(index.meta, directory), "sets": {},
                        "index_config": index.index_config.to_dict()}
            for name, s in index._sets.items():
                _write_index(s.index, tmp / f"{name}.faiss")
                manifest["sets"][name] = {"ntotal": s.index.ntotal,
                                          "rows": [[i, t, st] for i, (t, st) in s.rows.items()],
                                          "norms": [[i, w] for i, w in s.norms.items()]}
                if s.ann is not None:
                    _write_index(s.ann, tmp / f"{name}.{index.index_config.kind}.faiss")
                    manifest["sets"][name]["ann"] = {"ntotal": s.ann.ntotal, "trained_on": s.trained_on,
                                                     "info": s.info}
        manifest["files"] = {f.name: file_digest(f) for f in sorted(tmp.iterdir()) if f.suffix == ".faiss"}
        (tmp / MANIFEST).write_text(json.dumps(manifest))
        _fsync_dir(tmp)
        swap_in(tmp, directory)  # (a kill: see recover)
    return directory


CHECKPOINT_FROM_INDEX = "checkpoint_from_index"  # meta: the checkpoint's path relative to the index folder


def _with_relative_checkpoint(meta: dict, directory: Path) -> dict:
    """``meta`` plus where its checkpoint lies relative to ``directory`` (a project folder copied or moved whole,
    index and checkpoint together, then finds it: see :func:`recorded_checkpoint`)."""
    ckpt = meta.get("checkpoint")
    if not ckpt:
        return meta
    try:  # (from where the index will be: a --out that is a symlink is replaced by a folder there)
        rel = os.path.relpath(Path(ckpt).resolve(), directory.absolute().parent.resolve() / directory.name)
    except ValueError:  # (another drive, on Windows)
        return {k: v for k, v in meta.items() if k != CHECKPOINT_FROM_INDEX}
    return {**meta, CHECKPOINT_FROM_INDEX: Path(rel).as_posix()}  # (read on another OS too)


def _check_files(directory: Path, manifest: dict) -> None:
    """Each FAISS file hashes to what :func:`save` recorded (indexes saved before the field: unchecked): a
    flipped bit in a vector was read without a word, and scored pairs at 1e35."""
    files = manifest.get("files")
    if files is None:
        return
    if not isinstance(files, dict):
        raise CorruptArtefact(f"{directory / MANIFEST}: corrupt manifest (files)")
    for name, digest in files.items():
        f = directory / str(name)
        if not f.is_file():
            if name not in {f"{s}.faiss" for s in SETS}:  # an IVF/HNSW accelerator: rebuilt at the first search
                continue
            raise CorruptArtefact(f"{f}: index file is missing")
        if file_digest(f) != digest:
            raise CorruptArtefact(f"{f}: index file is damaged (its sha256 differs from the one saved in "
                                  f"{MANIFEST}): rebuild the index or restore it from a backup")


def recover(directory: str | os.PathLike) -> bool:
    """After a crash between :func:`save`'s two renames the snapshot is missing and the previous
    one is whole beside it: move it back (True). Call before deciding the snapshot is missing."""
    return recover_swap(directory, lambda old: (old / MANIFEST).exists())

def _read_manifest(directory: str | os.PathLike, recovering: bool = True) -> dict:
    """An index's manifest without its vectors (an interrupted save recovered first, unless ``recovering`` is
    False: a reader that must change nothing, e.g. beside a running server)."""
    directory = Path(directory)
    if recovering:
        recover(directory)
    if not (directory / MANIFEST).exists():
        raise InvalidInput(f"{directory}: not a QoQ index (no {MANIFEST})")
    manifest = read_json(directory / MANIFEST, "manifest")
    return manifest if isinstance(manifest, dict) else {}


def read_meta(directory: str | os.PathLike) -> dict:
    """The ``meta`` an index was saved with (policy, checkpoint, obs_keys, ...), without loading its vectors."""
    meta = _read_manifest(directory).get("meta")
    return meta if isinstance(meta, dict) else {}


def read_manifest_as_it_lies(directory: str | os.PathLike) -> dict:
    """An index's manifest, read without recovering anything (``qoq index info``: also a served store's snapshot);
    InvalidInput without one, CorruptArtefact for one that does not parse."""
    return _read_manifest(directory, recovering=False)


def read_set_counts(directory: str | os.PathLike) -> dict[str, dict[str, int]] | None:
    """Each set's trajectories and vectors as the manifest records them, read as it lies (nothing recovered: for a
    reader that must write nothing beside a running server); None without a readable manifest (a server between
    a snapshot's two renames, or no index)."""
    try:
        manifest = json.loads((Path(directory) / MANIFEST).read_text())
        sets = manifest["sets"]
        return {w: {"trajectories": len({str(r[1]) for r in sets[w]["rows"]}), "vectors": len(sets[w]["rows"])}
                for w in SETS}
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        return None


def read_config_hash(directory: str | os.PathLike) -> str:
    """The config hash an index was saved with (policy checkpoint + layers + projector)."""
    return str(_read_manifest(directory).get("config_hash", ""))


def load(cls: type["ValidationIndex"], directory: str | os.PathLike, expect_hash: str | None = None,
         verify: bool = True) -> "ValidationIndex":
    """``verify=False``: skip the files' sha256 (a process whose parent or driver loaded the same index just now:
    the featurizer child, Ray actors)."""
    directory = Path(directory)
    recover(directory)
    mpath = directory / MANIFEST
    if not mpath.exists():
        raise InvalidInput(f"{directory}: not a QoQ index (no {MANIFEST})")
    manifest = read_json(mpath, "manifest")
    try:
        return _load(cls, directory, mpath, manifest, expect_hash, verify)
    except (KeyError, TypeError, ValueError, AttributeError) as e:  # a manifest edited or cut short
        raise CorruptArtefact(f"{mpath}: corrupt manifest ({type(e).__name__}: {e})") from e

def _load(cls: type["ValidationIndex"], directory: Path, mpath: Path, manifest: dict, expect_hash: str | None,
          verify: bool = True) -> "ValidationIndex":

    if manifest.get("format") != FORMAT:
        raise CorruptArtefact(f"{mpath}: unknown index format {manifest.get('format')!r}")
    if expect_hash is not None and manifest["config_hash"] != expect_hash:
        raise ConfigMismatch(f"{directory}: index config hash {manifest['config_hash']} != {expect_hash}")
    try:
        icfg = IndexConfig.from_dict(manifest.get("index_config"))
    except (InvalidInput, TypeError) as e:
        raise CorruptArtefact(f"{mpath}: bad index_config ({e})") from e
    if verify:
        _check_files(directory, manifest)
    out = cls(manifest["dim"], manifest["config_hash"], manifest.get("meta"), icfg)
    out._next_id = manifest["next_id"]
    for name in SETS:
        fpath = directory / f"{name}.faiss"
        try:
            idx = faiss.read_index(str(fpath))
        except Exception as e:
            raise CorruptArtefact(f"{fpath}: unreadable FAISS index ({e})") from e
        info = manifest["sets"][name]
        if idx.ntotal != info["ntotal"] or idx.d != out.dim:
            raise CorruptArtefact(f"{fpath}: holds {idx.ntotal} vectors of dim {idx.d}, manifest says {info['ntotal']} of dim {out.dim}")
        rows = {int(i): (str(t), int(st)) for i, t, st in info["rows"]}
        idx = faiss.downcast_index(idx) if not isinstance(idx, faiss.IndexIDMap2) else idx
        ids = faiss.vector_to_array(idx.id_map) if isinstance(idx, faiss.IndexIDMap2) else None
        if ids is None or len(rows) != len(ids) or set(rows) != set(ids.tolist()) or (
                len(ids) and int(ids.max()) >= out._next_id):
            raise CorruptArtefact(f"{fpath}: its vector ids do not match the manifest's rows of the {name} set")
        norms = {int(i): float(w) for i, w in info.get("norms", [])}  # (none in indexes saved before them)
        if not set(norms) <= set(rows) or not all(np.isfinite(w) and w > 0 for w in norms.values()):
            raise CorruptArtefact(f"{mpath}: the {name} set's gradient norms do not match its rows")
        out._sets[name] = VectorSet(idx, rows, norms=norms)
        ann_info, apath = info.get("ann"), directory / f"{name}.{out.index_config.kind}.faiss"
        if ann_info and apath.exists():  # else rebuilt from the vectors at the first search
            try:
                ann = faiss.read_index(str(apath))  # already the concrete class
            except Exception as e:
                raise CorruptArtefact(f"{apath}: unreadable FAISS index ({e})") from e
            if ann.ntotal != idx.ntotal or ann.d != out.dim:
                raise CorruptArtefact(f"{apath}: holds {ann.ntotal} vectors, the set has {idx.ntotal}")
            s = out._sets[name]
            s.ann, s.trained_on, s.info = ann, int(ann_info.get("trained_on", ann.ntotal)), ann_info.get("info", {})
    return out


def recorded_checkpoint(index_dir: str | os.PathLike, meta: dict | None = None, say: bool = False) -> str:
    """The policy checkpoint an index records: where it lies relative to the index when that one is the index's
    checkpoint (its digest; a project folder copied or moved whole: ``rsync -a proj/ host:proj2/``, the copy's
    own, not the original's, which may since have been retrained), else the absolute path it was built with.
    ``say`` logs a checkpoint found by the relative path. :meth:`qoq.indexer.engine.Engine.load`'s digest check
    decides as before (a recorded path that is missing or differs: its error names both places)."""
    meta = read_meta(index_dir) if meta is None else meta
    recorded = meta["checkpoint"]
    moved = _moved_checkpoint(index_dir, meta)
    if moved is None or not moved.exists() or _same_file(moved, recorded):
        return recorded
    want = (meta.get("featurizer") or {}).get("checkpoint_digest")
    if want is None or file_digest(moved) != want:  # (not the index's: the recorded one, or the digest's error)
        return recorded if Path(recorded).exists() else str(moved)
    if say:
        why = "is not there" if not Path(recorded).exists() else "is not the one this index was built with" \
            if file_digest(recorded) != want else "is the same checkpoint, outside the index's folder"
        log.warning("%s: its policy checkpoint %s %s; using %s, where it lies relative to the index (moved or "
                    "copied together)", index_dir, recorded, why, moved)
    return str(moved)


def _same_file(a: Path, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # (b missing)
        return False


def _moved_checkpoint(index_dir: str | os.PathLike, meta: dict) -> Path | None:
    rel = meta.get(CHECKPOINT_FROM_INDEX)
    return Path(os.path.normpath(Path(index_dir).resolve() / Path(rel.replace("\\", "/")))) \
        if isinstance(rel, str) and rel else None


def beside_index(index_dir: str | os.PathLike, meta: dict, tried: str, missing: bool = True) -> str:
    """An error's word on the checkpoint where it lay relative to the index, beside the one ``tried`` (``missing``:
    that one is missing; else it is another checkpoint)."""
    moved = _moved_checkpoint(index_dir, meta)
    if moved is None or str(moved) == str(tried) or _same_file(moved, tried):
        return ""
    if missing:
        return f", nor at {moved}, where it lay relative to the index"
    return f"; nor is {moved}, where it lay relative to the index" if moved.exists() else ""
