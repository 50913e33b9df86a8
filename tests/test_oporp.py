import numpy as np
import pytest
import torch

from qoq.indexer.oporp import OPORP


def _dense_reference(x: torch.Tensor, proj: OPORP) -> torch.Tensor:
    """Materialise the permuted signed vector, pad to k*L, reshape, sum (the textbook OPORP)."""
    sign, bins = proj.signs_and_bins()
    out = torch.zeros(x.shape[0], proj.k, dtype=x.dtype)
    out.index_add_(1, bins, x * sign.to(x.dtype))
    return out


def _blocks(x: torch.Tensor, sizes):
    offs = np.cumsum([0] + [s for _, s in sizes])
    return {n: x[:, offs[i] : offs[i + 1]] for i, (n, _) in enumerate(sizes)}


def test_k_equal_d_is_a_signed_permutation():
    sizes = [("a", 37), ("b", 20), ("c", 7)]
    d = 64
    proj = OPORP(sizes, k=d, seed=1)
    x = torch.randn(5, d, dtype=torch.float64)
    z = proj.project(_blocks(x, sizes))
    np.testing.assert_allclose((z @ z.T).numpy(), (x @ x.T).numpy(), rtol=1e-12, atol=1e-12)
    _, bins = proj.signs_and_bins()
    assert sorted(bins.tolist()) == list(range(d))  # each coordinate its own bin


@pytest.mark.parametrize("binning", ["balanced", "unpadded"])
def test_streamed_layers_equal_dense_reference_and_d_not_divisible(binning):
    sizes = [("w", 123), ("b", 11), ("v", 116)]  # d = 250, k = 32: bins of 7 or 8
    proj = OPORP(sizes, k=32, seed=5, binning=binning)
    x = torch.randn(4, 250, dtype=torch.float64)
    z = proj.project(_blocks(x, sizes))
    torch.testing.assert_close(z, _dense_reference(x, proj))
    _, bins = proj.signs_and_bins()
    counts = np.bincount(bins.numpy(), minlength=32)
    assert counts.sum() == 250 and counts.max() <= proj.bin_len == 8


@pytest.mark.parametrize("d,k", [(250, 249), (8193, 8192), (10000, 8192), (250, 32), (135182, 2048)])
def test_balanced_bins_fill_every_bin_where_fixed_length_bins_left_up_to_half_empty(d, k):
    """Bins of ceil(d / k) coordinates (the old "unpadded" binning) can fill only ceil(d / L) of
    them: 125 of 249 for d = 250. Balanced bins hold floor(d / k) or ceil(d / k) each."""
    _, bins = OPORP([("g", d)], k, seed=2).signs_and_bins()
    counts = np.bincount(bins.numpy(), minlength=k)
    assert len(counts) == k and counts.min() == d // k and counts.max() == -(-d // k)
    _, old = OPORP([("g", d)], k, seed=2, binning="unpadded").signs_and_bins()
    assert len(np.unique(old.numpy())) == -(-d // -(-d // k))


def test_deterministic_per_seed():
    sizes = [("a", 1000)]
    a, b, c = OPORP(sizes, 64, seed=3), OPORP(sizes, 64, seed=3), OPORP(sizes, 64, seed=4)
    x = torch.randn(2, 1000)
    assert torch.equal(a.project({"a": x}), b.project({"a": x}))
    assert not torch.equal(a.project({"a": x}), c.project({"a": x}))


@pytest.mark.parametrize("d,k", [(256, 32), (250, 32), (250, 249), (250, 125)])
def test_unbiased_with_predicted_variance(d, k):
    """Over many seeds, <z(x), z(y)> averages to <x, y> with the OPORP paper's variance."""
    rng = np.random.default_rng(0)
    x = torch.tensor(rng.normal(size=d))
    y = torch.tensor(0.6 * x.numpy() + 0.8 * rng.normal(size=d))
    true = float(x @ y)
    n = 3000
    est = np.empty(n)
    for s in range(n):
        p = OPORP([("g", d)], k, seed=s)
        z = p.project({"g": torch.stack([x, y])})
        est[s] = float(z[0] @ z[1])
    se = est.std(ddof=1) / np.sqrt(n)
    assert abs(est.mean() - true) < 4 * se, (est.mean(), true, se)
    pred = OPORP.predicted_variance(x, y, k)
    if d % k == 0:  # the OPORP paper's Theorem 1
        assert pred == pytest.approx((d - k) / (d - 1) / k * (float(x @ x) * float(y @ y) + true ** 2
                                                               - 2 * float((x * x) @ (y * y))))
    # sample variance of n draws has relative s.e. ~ sqrt(2/n) ~ 2.6 % (more for heavy tails); allow 6 s.e.
    assert abs(est.var(ddof=1) / pred - 1) < 6 * np.sqrt(2 / n), (est.var(ddof=1), pred)
