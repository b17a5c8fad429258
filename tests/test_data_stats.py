"""Statistics and min-max normalization on numpy and torch."""

import numpy as np
import pytest
import torch

from pvi_pipeline.data.stats import compute_stats, normalize, unnormalize


def _data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 4)) * [1, 10, 0.1, 1] + [0, 5, -2, 0]
    x[:, 3] = 0.7  # a joint that never moves: zero range
    return x.astype(np.float32)


def test_compute_stats_values():
    x = _data()
    s = compute_stats(x)
    assert set(s) >= {"mean", "std", "min", "max", "q01", "q99"}
    np.testing.assert_allclose(s["mean"], x.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s["min"], x.min(0))
    np.testing.assert_allclose(s["q99"], np.quantile(x.astype(np.float64), 0.99, axis=0))
    assert all(len(v) == 4 for k, v in s.items() if k != "count")
    with pytest.raises(ValueError, match="NaN"):
        compute_stats(np.array([[np.nan, 1.0]]))


def test_normalize_numpy_range_and_inverse():
    x = _data()
    s = compute_stats(x)
    y = normalize(x, s)
    assert y.dtype == np.float32
    np.testing.assert_allclose(y[:, :3].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, :3].max(0), 1, atol=1e-6)
    np.testing.assert_array_equal(y[:, 3], 0)  # zero range -> 0, no division by zero
    np.testing.assert_allclose(unnormalize(y, s), x, atol=1e-5)


def test_normalize_torch_matches_numpy():
    x = _data()
    s = compute_stats(x)
    yt = normalize(torch.from_numpy(x), s)
    assert isinstance(yt, torch.Tensor) and yt.dtype == torch.float32
    np.testing.assert_allclose(yt.numpy(), normalize(x, s), atol=1e-6)
    back = unnormalize(yt[None], s)  # extra leading dims broadcast
    np.testing.assert_allclose(back[0].numpy(), x, atol=1e-5)
    assert torch.isfinite(yt).all()
