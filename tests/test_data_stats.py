"""Statistics (LeRobot's definitions, checked against an independent computation) and min-max
normalization on numpy and torch."""

import numpy as np
import pytest
import torch

from pvi_pipeline.data.stats import (
    STAT_KEYS,
    aggregate_stats,
    column_stats,
    compute_stats,
    image_stats,
    merge_image_stats,
    normalize,
    unnormalize,
)

# LeRobot compute_stats.py: DEFAULT_QUANTILES and the stat names it writes.
LEROBOT_QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
LEROBOT_KEYS = {"min", "max", "mean", "std", "count", *LEROBOT_QUANTILES}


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


# ---------------------------------------------------------------------------- LeRobot definitions


def _reference_stats(x: np.ndarray, axis) -> dict[str, np.ndarray]:
    """get_feature_stats from its definition: reductions over `axis`, population std, and
    quantiles (exact here; LeRobot estimates them from histograms)."""
    x = x.astype(np.float64)
    out = {
        "min": x.min(axis=axis),
        "max": x.max(axis=axis),
        "mean": x.mean(axis=axis),
        "std": np.sqrt(((x - x.mean(axis=axis, keepdims=True)) ** 2).mean(axis=axis)),
    }
    for name, q in LEROBOT_QUANTILES.items():
        out[name] = np.quantile(x, q, axis=axis)
    return out


def test_vector_stats_match_lerobot_definitions():
    x = _data()
    s = compute_stats(x)
    assert set(s) == LEROBOT_KEYS and set(STAT_KEYS) == LEROBOT_KEYS - {"count"}
    ref = _reference_stats(x, axis=0)
    for name, value in ref.items():
        assert np.asarray(s[name]).shape == (4,), name
        np.testing.assert_allclose(s[name], value, rtol=1e-12, atol=1e-12, err_msg=name)
    assert s["count"] == [500]
    assert s["q01"] <= s["q10"] <= s["q50"] <= s["q90"] <= s["q99"]


def test_index_column_stats_have_shape_one():
    frame_index = np.arange(37)
    s = column_stats(frame_index)
    assert set(s) == LEROBOT_KEYS
    assert all(len(v) == 1 for v in s.values())  # LeRobot keepdims for 1-D data: shape [1]
    ref = _reference_stats(frame_index, axis=0)
    for name, value in ref.items():
        np.testing.assert_allclose(s[name], [value], rtol=1e-12, err_msg=name)
    assert s["count"] == [37] and s["min"] == [0.0] and s["max"] == [36.0] and s["q50"] == [18.0]
    ts = column_stats((frame_index / 50).astype(np.float32))
    assert ts["max"] == [float(np.float32(36 / 50))]
    with pytest.raises(ValueError):
        column_stats(np.zeros((3, 2)))


def _reference_sample(n: int) -> list[int]:
    """sample_indices / estimate_num_samples (min 100, max 10000, power 0.75) from LeRobot."""
    lo = min(100, n)
    num = max(lo, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, num)).astype(int).tolist()


def _reference_image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """compute_episode_stats for an image feature: sampled frames, channel-first, downsampled
    when the larger side is >= 300 px (every int(side / 150)-th pixel), stats over (0, 2, 3)
    with keepdims, divided by 255 and squeezed to [3, 1, 1]; count = frames sampled."""
    imgs = frames[_reference_sample(len(frames))].transpose(0, 3, 1, 2)  # [N, C, H, W]
    _, _, h, w = imgs.shape
    if max(h, w) >= 300:
        k = int(w / 150) if w > h else int(h / 150)
        imgs = imgs[:, :, ::k, ::k]
    x = imgs.astype(np.float64)
    out = {
        "min": x.min(axis=(0, 2, 3), keepdims=True),
        "max": x.max(axis=(0, 2, 3), keepdims=True),
        "mean": x.mean(axis=(0, 2, 3), keepdims=True),
        "std": x.std(axis=(0, 2, 3), keepdims=True),
    }
    for name, q in LEROBOT_QUANTILES.items():
        out[name] = np.quantile(x, q, axis=(0, 2, 3), keepdims=True)
    out = {k: np.squeeze(v / 255.0, axis=0) for k, v in out.items()}
    out["count"] = np.array([len(imgs)])
    return out


@pytest.mark.parametrize("shape", [(150, 24, 40), (7, 300, 320)])  # 100 of 150 sampled / 2x downsampled
def test_image_stats_match_lerobot_definitions(shape):
    rng = np.random.default_rng(1)
    n, h, w = shape
    frames = rng.integers(0, 256, size=(n, h, w, 3), dtype=np.uint8)
    frames[..., 2] //= 3  # channels differ
    s = image_stats(frames)
    ref = _reference_image_stats(frames)
    assert set(s) == LEROBOT_KEYS
    for name, value in ref.items():
        assert np.asarray(s[name]).shape == ((3, 1, 1) if name != "count" else (1,)), name
        np.testing.assert_allclose(s[name], value, rtol=1e-12, atol=1e-12, err_msg=name)
    assert s["count"] == [len(_reference_sample(n))]
    assert s["count"] == ([100] if n == 150 else [7])


def _reference_aggregate(parts: list[dict]) -> dict[str, np.ndarray]:
    """aggregate_feature_stats: min of mins, max of maxes, count-weighted mean, pooled variance
    sum(c * (var + (mean - total_mean)^2)) / sum(c), summed count, quantiles count-weighted."""
    c = np.array([p["count"][0] for p in parts], dtype=np.float64)
    arr = {k: np.array([p[k] for p in parts], dtype=np.float64) for k in parts[0] if k != "count"}
    cw = c.reshape(-1, *[1] * (arr["mean"].ndim - 1))
    mean = (arr["mean"] * cw).sum(0) / c.sum()
    var = ((arr["std"] ** 2 + (arr["mean"] - mean) ** 2) * cw).sum(0) / c.sum()
    out = {"min": arr["min"].min(0), "max": arr["max"].max(0), "mean": mean, "std": np.sqrt(var)}
    for name in LEROBOT_QUANTILES:
        out[name] = (arr[name] * cw).sum(0) / c.sum()
    out["count"] = np.array([c.sum()])
    return out


def test_aggregate_follows_lerobot_rules_and_is_exact_for_moments():
    rng = np.random.default_rng(2)
    episodes = [rng.normal(loc=i, scale=1 + i, size=(n, 3)) for i, n in enumerate((40, 7, 120))]
    parts = [compute_stats(e) for e in episodes]
    agg = aggregate_stats(parts)
    assert set(agg) == LEROBOT_KEYS
    for name, value in _reference_aggregate(parts).items():
        np.testing.assert_allclose(agg[name], value, rtol=1e-12, err_msg=name)
    # min/max/mean/std/count of the merge are those of all frames at once; quantiles are not
    every = compute_stats(np.concatenate(episodes))
    for name in ("min", "max", "count"):
        assert agg[name] == every[name]
    for name in ("mean", "std"):
        np.testing.assert_allclose(agg[name], every[name], rtol=1e-12)
    # index-like [1] stats and image [3, 1, 1] stats merge by the same rules
    cols = [column_stats(np.arange(a, b)) for a, b in ((0, 10), (10, 35))]
    np.testing.assert_allclose(aggregate_stats(cols)["mean"], [17.0])
    assert aggregate_stats(cols)["count"] == [35]
    frames = [rng.integers(0, 256, size=(n, 8, 12, 3), dtype=np.uint8) for n in (5, 30)]
    img = [image_stats(f) for f in frames]
    merged = merge_image_stats(img)
    assert np.asarray(merged["q90"]).shape == (3, 1, 1) and merged["count"] == [35]
    for name, value in _reference_aggregate(img).items():
        np.testing.assert_allclose(merged[name], value, rtol=1e-12, err_msg=name)
    # stats missing from some parts (records of an older writer) are left out, the rest merge
    old = {k: v for k, v in parts[0].items() if k not in ("q10", "q50", "q90")}
    assert set(aggregate_stats([old, parts[1]])) == LEROBOT_KEYS - {"q10", "q50", "q90"}
