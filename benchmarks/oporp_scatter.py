"""OPORP's scatter (``indexer/oporp.py``: each layer's gradient block ``index_add_``-ed along dim 1 into a
``[B, 2k]`` accumulator, the sign folded into the bin index) against four other ways to compute the same
sketch, side by side in one run, each checked equal to it.

    python benchmarks/oporp_scatter.py --out benchmarks/results/oporp_scatter.json

Layouts: ``index_add_dim1`` (what OPORP does: ``OPORP.add_folded`` on a real layer's folded index, on row
chunks of about 4 MiB of the block as ``GradSampler.project`` scatters them, about 15 rows here), ``index_add_dim0_transposed`` (a ``[2k, B]`` accumulator
and the block transposed), ``csr_matmul`` (the sketch as a sparse ``[2k, n]`` CSR matrix times the block),
``scatter_add`` (the folded index expanded to the block's shape) and ``bincount_rows`` (one weighted
bincount per row). Shapes: one Linear layer of the serve benchmark's MLP (256 x 256 + bias into k = 2048)
and one of the paper's transformer (128 x 512 + bias into k = 8192), at the batch sizes the server's
micro-batches take (1-16) and the offline featurizer's (64). Times are the best of 5 rounds, one thread.
"""
from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
import results_file  # noqa: E402
from cpus import cpu_model  # noqa: E402
from timing import best_ms  # noqa: E402

from qoq.indexer.oporp import OPORP  # noqa: E402

torch.set_num_threads(1)


CACHE_BYTES = 4 << 20  # GradSampler.project's default: it scatters a few rows of a block at a time


def _oporp(acc: torch.Tensor, idx: torch.Tensor, blk: torch.Tensor) -> torch.Tensor:
    """The product's own path: ``OPORP.add_folded`` on row chunks of about CACHE_BYTES of the block."""
    step = max(1, CACHE_BYTES // (4 * idx.numel()))
    for lo in range(0, blk.shape[0], step):
        OPORP.add_folded(acc[lo:lo + step], idx, blk[lo:lo + step])
    return acc


def layouts(idx: torch.Tensor, k2: int) -> dict:
    n = idx.numel()
    order = torch.argsort(idx, stable=True)
    crow = torch.zeros(k2 + 1, dtype=torch.int64)
    crow[1:] = torch.cumsum(torch.bincount(idx, minlength=k2), 0)
    csr = torch.sparse_csr_tensor(crow, order, torch.ones(n), size=(k2, n), check_invariants=False)
    return {
        "index_add_dim1": lambda blk: _oporp(torch.zeros(blk.shape[0], k2), idx, blk),
        "index_add_dim0_transposed": lambda blk: torch.zeros(k2, blk.shape[0]).index_add_(0, idx, blk.t().contiguous()).t(),
        "csr_matmul": lambda blk: torch.sparse.mm(csr, blk.t()).t(),
        "scatter_add": lambda blk: torch.zeros(blk.shape[0], k2).scatter_add_(1, idx.expand(blk.shape[0], n), blk),
        "bincount_rows": lambda blk: torch.stack([torch.bincount(idx, weights=r, minlength=k2) for r in blk]),
    }


def main() -> int:
    import warnings

    p = results_file.parser(__doc__)
    p.add_argument("--out", required=True)
    p.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    a = p.parse_args()
    out = results_file.prepare(a.out)
    warnings.filterwarnings("ignore", message=".*[Ss]parse.*")  # (CSR is beta in torch: it says so on every build)
    shapes = {"mlp_256x257_k2048": (256 * 257, 2048), "transformer_512x129_k8192": (512 * 129, 8192)}
    res: dict = {"machine": {"cpu_model": cpu_model(), "platform": platform.platform(), "torch": torch.__version__,
                             "threads": torch.get_num_threads()}, "shapes": {}}
    g = torch.Generator().manual_seed(0)
    for name, (n, k) in shapes.items():
        idx = OPORP([("layer", n)], k, seed=0).folded_index("layer")  # (a real layer's bins and signs)
        fns = layouts(idx, 2 * k)
        rows = {}
        for b in (1, 6, 16, 64):
            blk = torch.randn(b, n, generator=g)
            ref = fns["index_add_dim1"](blk)
            us, err = {}, {}
            for lay, f in fns.items():
                err[lay] = float((f(blk) - ref).abs().max())
                us[lay] = 1e3 * best_ms(lambda: f(blk), 2 if a.quick else max(3, 400 // b), 2 if a.quick else 5)
            rows[str(b)] = {"us": us, "max_abs_diff_vs_index_add_dim1": err,
                            "slowdown_vs_index_add_dim1": {lay: us[lay] / us["index_add_dim1"] for lay in us},
                            "fastest": min(us, key=us.get)}
            print(f"{name} batch {b:3d}: " + "  ".join(f"{lay} {v:8.0f} us" for lay, v in us.items()), flush=True)
        res["shapes"][name] = rows
    results_file.write(out, res)
    print(f"wrote {out}")
    worst = max(v for rows in res["shapes"].values() for row in rows.values()
                for v in row["max_abs_diff_vs_index_add_dim1"].values())
    if worst > 1e-4:
        raise SystemExit(f"a layout computed another sketch: max abs difference {worst:.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
