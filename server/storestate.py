"""A pair store's ``state.json`` (its commit mark and trajectory list) and the checks made of it on
open: format, config hash, dims, and the index snapshot's checksums (server/store.py)."""
from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from qoq.indexer.config import file_digest
from qoq.indexer.errors import ConfigMismatch, CorruptArtefact, InvalidInput
from qoq.indexer.files import read_json, strict_dumps

from .storedir import STATE

FORMAT = "qoq.pair_store/3"      # /2: every chunk carries a crc32c checksum; /3: every chunk is written
FORMATS = ("qoq.pair_store/1", "qoq.pair_store/2", FORMAT)
CHECKSUM = "sha256"  # of the rest of state.json (``state_checksum``); absent in states QoQ wrote before it


@dataclass
class StoreState:
    config_hash: str
    dim: int
    obs_dim: int | None = None
    action_dim: int | None = None
    n_pairs: int = 0
    trajectories: list[str] = field(default_factory=list)
    finished: list[str] = field(default_factory=list)
    discarded: list[str] = field(default_factory=list)  # DiscardTrajectory'd: their rows stay, out of rankings
    maxes_version: int = 0           # equals the index snapshot's meta['store_version'] when in sync
    index_digest: dict = field(default_factory=dict)  # sha256 of each index snapshot file at that version
    store_id: str = ""  # random, fixed at creation; every snapshot of this store carries it ("": a store before it)
    stations: list[str] = field(default_factory=list)  # the station that sent each trajectory's first pair, by code
    #   ('' unknown; shorter than ``trajectories`` when the rest are unknown; absent from state.json while all are)

    def add_trajectories(self, ids: list[str], stations: list[str] | None = None) -> None:
        """Extend the trajectory list and its stations alike (each '' where not given): the one place both grow."""
        self.trajectories.extend(ids)
        self.stations.extend(stations if stations is not None else [""] * len(ids))


def state_checksum(d: dict) -> str:
    """sha256 of ``d`` (a state.json's fields but the checksum) as canonical strict JSON (what is written:
    NaN/Inf as null, as ``write_json_atomic`` writes them)."""
    return hashlib.sha256(strict_dumps(d, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_state(spath: Path, directory: Path, config_hash: str, dim: int) -> tuple[str, StoreState]:
    """``(format, state)`` of the store at ``directory`` (a fresh state when ``spath`` is absent);
    refuses another config hash or vector dim, and a state that is not a pair store's."""
    if not spath.exists():
        return FORMAT, StoreState(config_hash, dim, store_id=secrets.token_hex(8))
    raw = read_json(spath, "store state")
    if not isinstance(raw, dict):  # (valid JSON, not an object: was a TypeError traceback)
        raise CorruptArtefact(f"{spath}: not a QoQ pair store (its state is not a JSON object)")
    want = raw.pop(CHECKSUM, None)
    if want is not None and want != state_checksum(raw):
        raise CorruptArtefact(f"{spath}: the store's state fails its checksum (the file was edited or damaged; "
                              "restore it from a backup)")
    fmt = raw.pop("format", None)
    if fmt not in FORMATS:
        raise CorruptArtefact(f"{spath}: not a QoQ pair store")
    unknown = sorted(set(raw) - set(StoreState.__dataclass_fields__))
    if unknown:  # (a field a later QoQ writes: not damage, and rewriting the state without it would lose it)
        raise CorruptArtefact(f"{spath}: the store was written by a newer QoQ (its state has {', '.join(unknown)}): "
                              "open it with that version")
    try:
        state = StoreState(**raw)
    except TypeError as e:
        raise CorruptArtefact(f"{spath}: corrupt store state ({e})") from e
    if state.n_pairs < 0 or len(set(state.trajectories)) != len(state.trajectories):
        raise CorruptArtefact(f"{spath}: corrupt store state (bad pair count or repeated trajectory ids)")
    if not isinstance(state.stations, list) or len(state.stations) > len(state.trajectories) or not all(
            isinstance(x, str) for x in state.stations):
        raise CorruptArtefact(f"{spath}: corrupt store state (its stations are not a list of names by trajectory)")
    state.stations += [""] * (len(state.trajectories) - len(state.stations))
    if state.config_hash != config_hash:
        raise ConfigMismatch(f"store {directory} was written with config hash {state.config_hash}, "
                             f"the engine has {config_hash}: use another --store or the matching index")
    if state.dim != dim:
        raise ConfigMismatch(f"store {directory} holds vectors of dim {state.dim}, the engine {dim}")
    return fmt, state


def index_digest(index_dir: Path) -> dict[str, str]:
    """sha256 of each file of the snapshot. A FAISS file whose digest its manifest records (indexes since
    2026-12-24) takes that digest rather than being read again: the manifest itself is hashed here, and the
    load checks each file against it, so a changed file is still found -- and a snapshot of several GB is
    not read twice at every validation change and start (nor whole into memory, as ``read_bytes`` did)."""
    try:
        files = json.loads((index_dir / "index.json").read_text()).get("files") or {}
    except (OSError, ValueError, AttributeError):
        files = {}
    out = {}
    for p in sorted(index_dir.iterdir()):
        if p.is_file():
            claimed = files.get(p.name) if isinstance(files, dict) else None
            out[p.name] = claimed if isinstance(claimed, str) and p.name != "index.json" else file_digest(p)
    return out



def check_index(index_dir: Path, state: StoreState) -> None:
    """The index snapshot must hash to what the last commit recorded -- unless a crash hit a
    snapshot in progress (its ``store_version`` is newer than the commit; see LiveScorer._load). One
    older than the commit, or none (an index ``qoq index build`` wrote there, a backup restored), is
    not the set the stored scores were computed with."""
    want = state.index_digest
    if not want and not state.maxes_version:  # (no snapshot committed yet: one left by a store that died between
        return                                #  its first snapshot and commit is taken, its id replaced at the next)
    manifest = index_dir / "index.json"
    try:
        meta = json.loads(manifest.read_text())["meta"]
        version, owner = meta.get("store_version", 0), meta.get("store_id")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise CorruptArtefact(f"{manifest}: unreadable index manifest ({e})") from e
    if state.store_id and owner != state.store_id:  # (a newer one passed as a crash inside a snapshot)
        whose = f"store {owner}'s" if owner else "no store's (an index another tool wrote)"
        raise CorruptArtefact(f"{index_dir}: this validation snapshot is {whose}, not this store's "
                              f"({state.store_id}): it is not the set the stored scores were computed with; put the "
                              "store's own snapshot back, or start a new --store")
    if not isinstance(version, int) or version < state.maxes_version:  # (it was served as the store's own)
        what = f"version {version}, older than" if isinstance(version, int) and version else "none of"
        raise CorruptArtefact(f"{index_dir}: this validation snapshot is {what} the store's last commit "
                              f"(version {state.maxes_version}): it is not the set the stored scores were computed "
                              "with (an index written there by another tool, or one restored from a backup); put "
                              "the store's own snapshot back, or start a new --store")
    if version > state.maxes_version or not want:
        return
    got = index_digest(index_dir)
    for name, digest in want.items():
        if got.get(name) != digest:
            raise CorruptArtefact(f"{index_dir / name}: index snapshot file is missing or corrupt "
                                  "(checksum differs from the store's last commit)")


def recorded_identity(directory: Path) -> tuple[str, int]:
    """The config hash and vector dim a store's state.json records, for a tool that opens a store with no engine
    (``qoq store``); the open then checks the rest (its checksum, format, rows)."""
    spath = directory / STATE
    if not directory.is_dir():
        raise InvalidInput(f"{directory}: no such pair store (not a folder)")
    if not spath.exists():
        raise InvalidInput(f"{directory}: not a QoQ pair store (it holds no {STATE})")
    raw = read_json(spath, "store state")
    if not isinstance(raw, dict) or not isinstance(raw.get("config_hash"), str) or type(raw.get("dim")) is not int:
        raise CorruptArtefact(f"{spath}: not a QoQ pair store (no config hash and vector dim in its state)")
    return raw["config_hash"], raw["dim"]
