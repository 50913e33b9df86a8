"""Featurizer throughput: QoQ (vmap grad + streamed OPORP) vs the naive per-pair path, and
OPORP bandwidth vs a plain numpy copy of the same gradient bytes, side by side in one run.

    python benchmarks/featurize.py --out benchmarks/results/featurize.json [--pairs 512]

The naive path is the obvious implementation: per pair, ``loss.backward()``, flatten the selected
gradients, normalise, multiply by the OPORP signs and ``index_add_`` into k bins.
"""
from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from qoq.indexer.config import ProjectorConfig
from qoq.indexer.featurize import Featurizer
from qoq.indexer.policies import build

sys.path.insert(0, str(Path(__file__).parent))  # (sibling modules, also when a test loads this file)
import results_file  # noqa: E402
from cpus import cpu_model  # noqa: E402


def _best(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def naive_featurize(policy, names, sign, bins, k, obs, act) -> np.ndarray:
    params = dict(policy.named_parameters())
    sel = [params[n] for n in names]
    for p in sel:
        p.requires_grad_(True)
    out = np.empty((len(obs), k), np.float32)
    for i in range(len(obs)):
        policy.zero_grad(set_to_none=True)
        policy.per_sample_loss(obs[i : i + 1], act[i : i + 1])[0].backward()
        g = torch.cat([p.grad.reshape(-1) for p in sel])
        g = g / g.norm()
        z = torch.zeros(k).index_add_(0, bins, g * sign)
        out[i] = (z / z.norm()).numpy()
    for p in sel:
        p.requires_grad_(False)
    return out


def bench_policy(name: str, kwargs: dict, pairs: int, naive_pairs: int, k: int, batch: int, repeats: int) -> dict:
    torch.manual_seed(0)
    policy = build(name, obs_dim=23, action_dim=7, **kwargs).eval()
    feat = Featurizer(policy, projector=ProjectorConfig(k), batch_size=batch)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(pairs, policy.history, 23)).astype(np.float32)
    act = rng.normal(size=(pairs, 7)).astype(np.float32)

    t_qoq = _best(lambda: feat.featurize(obs, act), repeats)
    sign, bins = feat.projector.signs_and_bins()
    o_t, a_t = torch.from_numpy(obs[:naive_pairs]), torch.from_numpy(act[:naive_pairs])
    t_naive = _best(lambda: naive_featurize(policy, feat.param_names, sign, bins, k, o_t, a_t), max(1, repeats - 1))
    # agreement of the two paths (same math, different kernels)
    n = min(8, naive_pairs)
    ref = naive_featurize(policy, feat.param_names, sign, bins, k, o_t[:n], a_t[:n])
    max_err = float(np.abs(ref - feat.featurize(obs[:n], act[:n])).max())

    # OPORP alone on one batch of real gradient blocks, vs numpy copy of the same bytes
    grads = feat.raw_gradients(torch.from_numpy(obs[:batch]), torch.from_numpy(act[:batch]))
    blocks = {n: g.reshape(batch, -1).contiguous() for n, g in grads.items()}
    nbytes = sum(b.numel() * 4 for b in blocks.values())
    arrays = [b.numpy() for b in blocks.values()]
    t_oporp = _best(lambda: feat.projector.project(blocks), repeats + 2)
    t_copy = _best(lambda: [a.copy() for a in arrays], repeats + 2)
    # one call on a small batch, as the server's micro-batches are (per-call overhead dominates there)
    small = {str(b): 1e3 * _best(lambda b=b: feat.featurize(obs[:b], act[:b]), repeats + 2) for b in (1, 4, 16)}
    return {
        "policy": name, "selected_params": feat.n_params, "k": k, "batch_size": batch, "pairs": pairs,
        "small_batch_call_ms": small,
        "qoq_pairs_per_s": pairs / t_qoq, "naive_pairs_per_s": naive_pairs / t_naive,
        "speedup": (pairs / t_qoq) / (naive_pairs / t_naive),
        "oporp_gbps": nbytes / t_oporp / 1e9, "copy_gbps": nbytes / t_copy / 1e9,
        "oporp_over_copy": t_copy / t_oporp, "max_abs_diff_vs_naive": max_err,
    }


def main() -> None:
    ap = results_file.parser(__doc__)
    ap.add_argument("--out", default="benchmarks/results/featurize.json")
    ap.add_argument("--pairs", type=int, default=512, help="transformer pairs featurized by QoQ (the MLP: 4x)")
    ap.add_argument("--naive-pairs", type=int, default=128, help="pairs through the naive per-pair path (the MLP: 2x)")
    ap.add_argument("--k", type=int, default=8192, help="OPORP bins")
    ap.add_argument("--batch", type=int, default=64, help="featurizer batch (the MLP: 4x)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is kept")
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's own, recorded)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    results_file.prepare(a.out)
    tr = bench_policy("transformer", {}, a.pairs, a.naive_pairs, a.k, a.batch, a.repeats)
    mlp = bench_policy("mlp", {}, a.pairs * 4, a.naive_pairs * 2, a.k, a.batch * 4, a.repeats)
    res = {**tr, "mlp": mlp, "machine": {"cpu_threads": torch.get_num_threads(), "cpu_model": cpu_model(),
                                          "torch": torch.__version__,
                                          "platform": platform.platform(), "cuda": torch.cuda.is_available()},
           "command": "python benchmarks/featurize.py " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items()
                                                                  if v is not None)}  # (--threads None: refused)
    out = results_file.write(a.out, res)
    for r in (tr, mlp):
        print(f"{r['policy']:12s} {r['selected_params']:>9,d} params  qoq {r['qoq_pairs_per_s']:8.1f} pairs/s  "
              f"naive {r['naive_pairs_per_s']:8.1f}  speedup {r['speedup']:.2f}x  "
              f"OPORP {r['oporp_gbps']:.2f} GB/s vs copy {r['copy_gbps']:.2f} GB/s  one call at batch 1/4/16: "
              + "/".join(f"{v:.2f}" for v in r["small_batch_call_ms"].values()) + " ms")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
