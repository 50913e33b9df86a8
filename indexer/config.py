"""Frozen configuration and the config hash every artefact records.

Two artefacts can be mixed (a validation index and the store of scored pairs, say) only when their
hashes agree: the hash covers the policy checkpoint's digest, the selected layers, the projector
(k, seed, binning) and the loss kind, i.e. everything that decides what a gradient vector means.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

DEFAULT_PROJ_DIM = 8192
BINNINGS = ("balanced", "unpadded")


@dataclass(frozen=True)
class ProjectorConfig:
    """OPORP settings. ``proj_dim=None`` means exact: no projection, full normalised gradients."""

    proj_dim: int | None = DEFAULT_PROJ_DIM
    seed: int = 0
    # "balanced": bins of floor(d / k) or ceil(d / k) permuted coordinates (OPORP's bins when k divides
    # d); "unpadded": artefacts written before it (bins of ceil(d / k): when k does not divide d up to
    # half of them stay empty). Artefacts without the field are "unpadded" and keep their config hash.
    binning: str = "balanced"

    def __post_init__(self) -> None:
        if self.proj_dim is not None and self.proj_dim < 1:
            raise ValueError(f"proj_dim must be >= 1 or None, got {self.proj_dim}")
        if self.binning not in BINNINGS:
            raise ValueError(f"binning must be one of {BINNINGS}, got {self.binning!r}")


@dataclass(frozen=True)
class FeaturizerConfig:
    """What a gradient vector is: which policy/checkpoint, which layers, which projection."""

    policy: str
    checkpoint_digest: str
    layers: tuple[str, ...]
    projector: ProjectorConfig = field(default_factory=ProjectorConfig)
    loss_kind: str = "gaussian_nll"
    history: int = 1
    params_digest: str = ""  # hash of the selected parameters' names and shapes

    def to_dict(self) -> dict:
        d = asdict(self)
        d["layers"] = list(self.layers)
        if d["projector"]["binning"] == "unpadded":  # as written before the field existed (same hash)
            del d["projector"]["binning"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FeaturizerConfig":
        return cls(
            policy=d["policy"],
            checkpoint_digest=d["checkpoint_digest"],
            layers=tuple(d["layers"]),
            projector=ProjectorConfig(**{"binning": "unpadded", **d["projector"]}),
            loss_kind=d["loss_kind"],
            history=d.get("history", 1),
            params_digest=d.get("params_digest", ""),
        )

    def config_hash(self) -> str:
        """Hash of everything that fixes the meaning of a vector: policy spec, checkpoint digest,
        layer patterns and the parameters they selected, projector, loss kind, history."""
        d = self.to_dict()
        blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def config_differences(was: dict, now: dict) -> list[str]:
    """What differs between two :meth:`FeaturizerConfig.to_dict` records, in words (``k 4096 -> 2048``): a config
    hash alone told an operator nothing of what to rebuild."""
    def get(d: dict, *keys: str) -> object:
        for k in keys:
            d = d.get(k) if isinstance(d, dict) else None
        return d

    def short(v: object, name: str) -> str:
        if v is None:
            return "exact" if name == "k" else "unpadded" if name == "binning" else "(none)"
        return f"{v[:12]}..." if "digest" in name and isinstance(v, str) and len(v) > 16 else str(v)

    rows = (("policy", ("policy",)), ("layers", ("layers",)), ("k", ("projector", "proj_dim")),
            ("projection seed", ("projector", "seed")), ("binning", ("projector", "binning")),
            ("checkpoint (digest)", ("checkpoint_digest",)), ("loss", ("loss_kind",)), ("history", ("history",)),
            ("selected parameters (digest)", ("params_digest",)))
    def value(d: dict, name: str, keys: tuple[str, ...]) -> object:  # (a record from before binning: unpadded)
        v = get(d, *keys)
        return "unpadded" if name == "binning" and v is None else v

    return [f"{name} {short(get(was, *keys), name)} -> {short(get(now, *keys), name)}" for name, keys in rows
            if value(was, name, keys) != value(now, name, keys)]


def file_digest(path: str | Path) -> str:
    """sha256 of a checkpoint file, or of a checkpoint folder (e.g. config.json + weights): its files'
    relative paths and contents, in sorted order."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        if path.is_dir():
            h.update(p.relative_to(path).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def folder_files(path: str | Path) -> dict[str, int] | None:
    """A checkpoint folder's files (relative path -> size), recorded beside its digest so that a mismatch
    can say what changed in it; None for a checkpoint file."""
    path = Path(path)
    if not path.is_dir():
        return None
    return {p.relative_to(path).as_posix(): p.stat().st_size for p in sorted(path.rglob("*")) if p.is_file()}


def digest_mismatch(path: str | Path, recorded: dict[str, int] | None) -> str:
    """Why checkpoint ``path`` no longer hashes to an index's digest, as far as the files it ``recorded``
    (:func:`folder_files`) tell: a file written into a checkpoint folder changes its digest."""
    now = folder_files(path)
    if now is None or not isinstance(recorded, dict):
        return "the index was built with another checkpoint, or this one changed since"
    changes = [(what, sorted(names)) for what, names in (
        ("added", set(now) - set(recorded)), ("removed", set(recorded) - set(now)),
        ("changed", {n for n in set(now) & set(recorded) if now[n] != recorded[n]})) if names]
    if not changes:
        return "a file in it changed since the index was built, or it is another checkpoint"
    said = "; ".join(f"{what} {', '.join(names[:5])}{' ...' if len(names) > 5 else ''}" for what, names in changes)
    return (f"since the index was built, files of the folder were {said} -- its digest covers every file in it: "
            "move files that are not the checkpoint's out of it")
