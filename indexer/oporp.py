"""OPORP: one permutation + one random projection (Li & Li, 2023), streamed layer by layer.

For a gradient of total length d split over layers, a seeded permutation ``pos`` places
coordinate i at position ``pos[i]`` of the permuted vector, a seeded Rademacher vector ``s``
flips its sign, and the permuted signed vector is cut into k contiguous bins of ``floor(d / k)``
or ``ceil(d / k)`` coordinates: ``bin(i) = pos[i] * k // d``. Bin j is the sum of its coordinates:

    z_j = sum_{i : bin(i) == j} s_i * x_i

so ``<z(x), z(y)>`` is an unbiased estimate of ``<x, y>`` (the signs are independent) with

    Var = p * (|x|^2 |y|^2 + <x,y>^2 - 2 sum_i x_i^2 y_i^2),  p = sum_j n_j (n_j - 1) / (d (d - 1)),

p being the chance that two coordinates share a bin (n_j: bin sizes). When k divides d this is the
OPORP paper's Theorem 1, ``p = (d - k) / (d - 1) / k``; otherwise the balanced sizes give the
smallest p of any k bins (zero-padding to ``k * ceil(d / k)``, the paper's remedy, leaves bins
empty at random and costs up to twice the variance when d is just above k). With k >= d every bin
holds at most one coordinate: a signed permutation, inner products exact.

The features are normalised again after the projection (``Featurizer``), so a score is the cosine of
``z(x)`` and ``z(y)``: the OPORP paper's normalised estimator, not the unbiased raw one above -- nearly
unbiased (a bias of about -2e-3 at k = 100, under 5e-4 from k = 512, in a numeric check) at about a third
of the raw estimator's variance.

``binning="unpadded"`` (artefacts written before): bins of fixed length ``L = ceil(d / k)``,
``bin(i) = pos[i] // L``, so when k does not divide d only ``ceil(d / L)`` bins can fill.

Implementation: every coordinate's (bin, sign) is precomputed per layer; the sign is folded into
the bin index (bins [0, k) for +1, [k, 2k) for -1) so each layer is one ``index_add_`` of its
gradient block into a [B, 2k] accumulator -- no multiply temp, no dense d x k matrix, no
concatenated permuted copy. The result is ``acc[:, :k] - acc[:, k:]``.
"""
from __future__ import annotations

import hashlib
from typing import Mapping, Sequence

import torch


class OPORP:
    """Projects per-layer gradient blocks ``{name: Tensor[B, n_name]}`` to ``Tensor[B, k]``."""

    def __init__(self, layer_sizes: Sequence[tuple[str, int]], k: int, seed: int = 0, device: str | torch.device = "cpu",
                 binning: str = "balanced") -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.layer_sizes = [(n, int(s)) for n, s in layer_sizes]
        self.d = sum(s for _, s in self.layer_sizes)
        if self.d == 0:
            raise ValueError("no coordinates to project")
        self.k = k
        self.seed = seed
        self.bin_len = -(-self.d // k)
        g = torch.Generator().manual_seed(seed)
        pos = torch.randperm(self.d, generator=g)
        neg = torch.randint(0, 2, (self.d,), generator=g).bool()
        if binning == "balanced":
            bins = pos * k // self.d
        elif binning == "unpadded":
            bins = pos // self.bin_len
        else:
            raise ValueError(f"unknown binning {binning!r}")
        self.binning = binning
        folded = bins + k * neg.long()
        self._index: dict[str, torch.Tensor] = {}
        off = 0
        for name, size in self.layer_sizes:
            self._index[name] = folded[off : off + size].to(device)
            off += size

    def digest(self) -> str:
        """A hash of the projection itself (every coordinate's bin and sign): the seed names it only
        as far as ``torch.randperm`` draws the same permutation from it, which no torch release promises."""
        h = hashlib.sha256(f"{self.k}:{self.d}".encode())
        for n, _ in self.layer_sizes:
            h.update(self._index[n].cpu().to(torch.int64).numpy().astype("<i8").tobytes())
        return h.hexdigest()[:16]

    def signs_and_bins(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The full (sign, bin) vectors in layer order -- for tests and references only."""
        folded = torch.cat([self._index[n].cpu() for n, _ in self.layer_sizes])
        return 1.0 - 2.0 * (folded >= self.k).float(), folded % self.k

    def project(self, blocks: Mapping[str, torch.Tensor]) -> torch.Tensor:
        first = next(iter(blocks.values()))
        acc = self.accumulator(first.shape[0], first.dtype, first.device)
        for name, _ in self.layer_sizes:
            self.add(acc, name, blocks[name])
        return self.finish(acc)

    # The streaming interface: accumulate blocks of any rows/layers in any order, then finish.
    def accumulator(self, rows: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> torch.Tensor:
        return torch.zeros(rows, 2 * self.k, dtype=dtype, device=device)

    def folded_index(self, name: str) -> torch.Tensor:
        """Layer ``name``'s coordinates' bins with the sign folded in (``[0, k)``: +1, ``[k, 2k)``: -1)."""
        return self._index[name]

    def add(self, acc: torch.Tensor, name: str, block: torch.Tensor) -> None:
        self.add_folded(acc, self._index[name], block)

    @staticmethod
    def add_folded(acc: torch.Tensor, folded: torch.Tensor, block: torch.Tensor) -> None:
        """Scatter ``block[B, n]`` whose coordinates have folded indices ``folded[n]`` into ``acc``."""
        acc.index_add_(1, folded, block.reshape(block.shape[0], -1))

    def finish(self, acc: torch.Tensor) -> torch.Tensor:
        return acc[:, : self.k] - acc[:, self.k :]

    @staticmethod
    def predicted_variance(x: torch.Tensor, y: torch.Tensor, k: int) -> float:
        """The variance of the inner-product estimate for vectors x, y with balanced bins (see module doc)."""
        d = x.numel()
        if d < 2:
            return 0.0
        edges = -(-torch.arange(k + 1, dtype=torch.float64) * d // k)  # ceil(j d / k): bin j is [edges[j], edges[j+1])
        n = edges[1:] - edges[:-1]
        p = float((n * (n - 1)).sum()) / (d * (d - 1))
        a = float(x @ y)
        return p * (float(x @ x) * float(y @ y) + a * a - 2 * float((x * x) @ (y * y)))
