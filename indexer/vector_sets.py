"""What an index's two validation sets are made of and how they are searched: ``SETS`` (the positive
and the negative set), :class:`IndexConfig` (exact ``flat`` or approximate ``ivf`` / ``hnsw``, recorded in
the manifest) and :class:`VectorSet` (one set's FAISS stores, rows and norms). Held apart from
:mod:`qoq.indexer.index` so that :mod:`qoq.indexer.snapshot` reads them without importing the index."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import faiss
import numpy as np

from .errors import CorruptArtefact, InvalidInput

SETS = ("positive", "negative")


IndexKind = Literal["flat", "ivf", "hnsw"]
KINDS = ("flat", "ivf", "hnsw")


@dataclass(frozen=True)
class IndexConfig:
    """How ``max_ip`` searches a set: exact ``flat``, or approximate ``ivf`` / ``hnsw``."""

    kind: IndexKind = "flat"
    nlist: int = 1024
    nprobe: int = 32
    hnsw_m: int = 32
    ef_search: int = 128
    ef_construction: int = 80

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InvalidInput(f"index kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("nlist", "nprobe", "hnsw_m", "ef_search", "ef_construction"):
            if int(getattr(self, name)) < 1:
                raise InvalidInput(f"IndexConfig.{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)

    def search(self) -> dict:
        """The fields that shape ``kind``'s search (a flat index's ``nlist`` is never used): two configs
        with equal ``search()`` give the same scores."""
        used = {"flat": (), "ivf": ("nlist", "nprobe"), "hnsw": ("hnsw_m", "ef_search", "ef_construction")}
        return {"kind": self.kind, **{f: getattr(self, f) for f in used[self.kind]}}

    def describe(self) -> str:
        """The search in words: ``flat, exact`` / ``ivf, nlist 1024, nprobe 32`` / ``hnsw, M 32, ef_search 128,
        ef_construction 80`` (every field :meth:`search` compares)."""
        return {"flat": "flat, exact", "ivf": f"ivf, nlist {self.nlist}, nprobe {self.nprobe}",
                "hnsw": f"hnsw, M {self.hnsw_m}, ef_search {self.ef_search}, ef_construction {self.ef_construction}"}[self.kind]

    @classmethod
    def from_dict(cls, d: dict | None) -> "IndexConfig":
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise CorruptArtefact(f"unknown index config fields {sorted(unknown)}")
        return cls(**d)


@dataclass
class VectorSet:
    index: faiss.IndexIDMap2
    rows: dict[int, tuple[str, int]]  # faiss id -> (trajectory id, step)
    ann: faiss.Index | None = None  # approximate accelerator (ivf/hnsw), None = not built
    trained_on: int = 0
    info: dict = field(default_factory=dict)
    norms: dict[int, float] = field(default_factory=dict)  # faiss id -> |P(raw gradient)| (mean influence)
    mean_direction: np.ndarray | None = None  # mean_ip's unit total gradient, None after a change
    n_rows: dict[str, int] = field(init=False)  # trajectory id -> its number of rows (kept with ``rows``)

    def __post_init__(self) -> None:
        self.n_rows = {}
        for t, _ in self.rows.values():
            self.n_rows[t] = self.n_rows.get(t, 0) + 1
