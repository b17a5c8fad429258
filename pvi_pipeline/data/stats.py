"""Normalization statistics and min-max scaling to [-1, 1] (GR00T N1.5's state/action convention).

Works on numpy arrays and torch tensors alike; stats are plain dicts of lists so they travel in
JSON (LeRobot `meta/stats.json`, cache attributes, run configs).

The statistics are LeRobot's (`lerobot/datasets/compute_stats.py`, docs/reference/lerobot_format.md
§2.6-2.7): `min`, `max`, `mean`, `std` (population), `count` and the quantiles `q01`, `q10`,
`q50`, `q90`, `q99` (`DEFAULT_QUANTILES`). Vectors [N, D] give lists of D values, 1-D columns
(timestamp, frame_index, ...) lists of one value, images lists shaped [3, 1, 1] (per channel, in
[0, 1], on sampled and downsampled frames). Quantiles here are exact (`np.quantile`, linear
interpolation) where LeRobot estimates them from histograms. `aggregate_stats` merges
per-episode stats with LeRobot's `aggregate_stats` rules.
"""

from __future__ import annotations

import numpy as np

# LeRobot's DEFAULT_QUANTILES, by stat name.
QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_KEYS = ("mean", "std", "min", "max", *QUANTILES)


def compute_stats(x) -> dict[str, list[float]]:
    """Per-dimension statistics of x [N, D]: mean, std, min, max, q01, q10, q50, q90, q99 (lists
    of D floats), and `count` ([N]) as LeRobot's stats.json has it."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"compute_stats expects a non-empty [N, D] array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("compute_stats: input has NaN or inf values")
    qs = np.quantile(x, list(QUANTILES.values()), axis=0)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        **{name: q.tolist() for name, q in zip(QUANTILES, qs, strict=True)},
        "count": [int(x.shape[0])],
    }


def column_stats(x) -> dict[str, list[float]]:
    """Stats of a 1-D column [N] (timestamp, frame_index, episode_index, index, task_index): every
    stat a list of one value, as LeRobot keeps them (`keepdims` for 1-D data, shape [1])."""
    x = np.asarray(x)
    if x.ndim != 1:
        raise ValueError(f"column_stats expects a 1-D array, got shape {x.shape}")
    return compute_stats(x[:, None])


def _bounds(x, stats: dict):
    """min and max as arrays/tensors matching x's library, dtype and device."""
    lo = np.asarray(stats["min"], dtype=np.float64)
    hi = np.asarray(stats["max"], dtype=np.float64)
    if type(x).__module__.startswith("torch"):
        import torch

        lo = torch.as_tensor(lo, dtype=x.dtype, device=x.device)
        hi = torch.as_tensor(hi, dtype=x.dtype, device=x.device)
        return lo, hi, (hi - lo) > 0
    x_dtype = np.asarray(x).dtype if np.issubdtype(np.asarray(x).dtype, np.floating) else np.float32
    return lo.astype(x_dtype), hi.astype(x_dtype), (hi - lo) > 0


def normalize(x, stats: dict):
    """Map x [..., D] from [min, max] to [-1, 1] per dimension.

    Dimensions with zero range (min == max, e.g. a joint that never moved) map to 0 instead of
    dividing by zero. Values outside the training range are not clipped.
    """
    lo, hi, ok = _bounds(x, stats)
    span = hi - lo
    if type(x).__module__.startswith("torch"):
        import torch

        safe = torch.where(ok, span, torch.ones_like(span))
        return torch.where(ok, 2 * (x - lo) / safe - 1, torch.zeros_like(x))
    x = np.asarray(x, dtype=lo.dtype)
    safe = np.where(ok, span, 1)
    return np.where(ok, 2 * (x - lo) / safe - 1, 0).astype(lo.dtype)


def unnormalize(x, stats: dict):
    """Inverse of `normalize`: [-1, 1] back to [min, max]; zero-range dimensions return min."""
    lo, hi, _ = _bounds(x, stats)
    if type(x).__module__.startswith("torch"):
        return (x + 1) / 2 * (hi - lo) + lo
    x = np.asarray(x, dtype=lo.dtype)
    return ((x + 1) / 2 * (hi - lo) + lo).astype(lo.dtype)


def estimate_num_samples(
    dataset_len: int, min_num_samples: int = 100, max_num_samples: int = 10_000, power: float = 0.75
) -> int:
    """How many frames of an episode LeRobot samples for image stats (`estimate_num_samples`)."""
    if dataset_len < min_num_samples:
        min_num_samples = dataset_len
    return max(min_num_samples, min(int(dataset_len**power), max_num_samples))


def sample_indices(data_len: int) -> list[int]:
    """Evenly spaced frame indices, `estimate_num_samples` of them (LeRobot `sample_indices`)."""
    num_samples = estimate_num_samples(data_len)
    return np.round(np.linspace(0, data_len - 1, num_samples)).astype(int).tolist()


def auto_downsample_height_width(frames: np.ndarray, target_size: int = 150, max_size_threshold: int = 300):
    """LeRobot's `auto_downsample_height_width` for [T, H, W, C] frames: frames whose larger side
    is at least `max_size_threshold` keep every k-th row and column, k = int(larger side / target)."""
    height, width = frames.shape[1:3]
    if max(width, height) < max_size_threshold:
        return frames
    factor = int(width / target_size) if width > height else int(height / target_size)
    return frames[:, ::factor, ::factor]


def _quantiles_from_counts(counts: np.ndarray, qs) -> np.ndarray:
    """np.quantile (linear method) of integer values 0..len(counts)-1 given their counts."""
    n = int(counts.sum())
    cum = np.cumsum(counts)
    out = []
    for q in qs:
        h = (n - 1) * q
        lo = int(np.floor(h))
        hi = min(lo + 1, n - 1)
        a, b = (float(np.searchsorted(cum, k, side="right")) for k in (lo, hi))
        out.append(a + (b - a) * (h - lo))
    return np.asarray(out)


def image_stats(frames: np.ndarray, max_frames: int | None = None) -> dict[str, list]:
    """Per-channel stats of uint8 frames [T, H, W, 3] scaled to [0, 1], shaped [3, 1, 1] as LeRobot
    stores image stats: min, max, mean, std, the quantiles and `count` (frames sampled).

    Frames are sampled and downsampled as LeRobot does (`sample_indices`,
    `auto_downsample_height_width`); `max_frames` caps the sample instead (evenly spaced).
    Computed from per-channel value counts, so quantiles are exact and cheap.
    """
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"image_stats expects uint8 frames [T, H, W, 3], got {frames.dtype} {frames.shape}")
    if max_frames is None:
        idx = np.asarray(sample_indices(len(frames)))
    else:
        idx = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)
    px = auto_downsample_height_width(frames[idx]).reshape(-1, 3)
    values = np.arange(256, dtype=np.float64)
    stats: dict[str, list] = {k: [] for k in ("mean", "std", "min", "max", *QUANTILES)}
    for c in range(3):
        counts = np.bincount(px[:, c], minlength=256).astype(np.float64)
        n = counts.sum()
        mean = (counts * values).sum() / n
        nz = np.flatnonzero(counts)
        stats["mean"].append(mean)
        stats["std"].append(np.sqrt((counts * (values - mean) ** 2).sum() / n))
        stats["min"].append(float(nz[0]))
        stats["max"].append(float(nz[-1]))
        for name, q in zip(QUANTILES, _quantiles_from_counts(counts, QUANTILES.values()), strict=True):
            stats[name].append(q)
    out: dict[str, list] = {k: (np.asarray(v) / 255.0).reshape(3, 1, 1).tolist() for k, v in stats.items()}
    out["count"] = [int(len(idx))]
    return out


def aggregate_stats(parts: list[dict]) -> dict[str, list]:
    """Merge per-episode stats of one feature as LeRobot's `aggregate_feature_stats` does:
    min of the mins, max of the maxes, count-weighted mean, pooled variance
    (sum of count * (var + (mean - total_mean)^2) / total count), summed count, and each quantile
    the count-weighted average of the per-episode quantiles. Works for any stat shape ([D],
    [1], [3, 1, 1]); only stats present in every part are merged."""
    if not parts:
        raise ValueError("aggregate_stats: no stats to aggregate")
    keys = [k for k in parts[0] if all(k in p for p in parts)]
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    total = counts.sum()
    means = np.stack([np.asarray(p["mean"], dtype=np.float64) for p in parts])
    w = counts.reshape(-1, *[1] * (means.ndim - 1))
    mean = (means * w).sum(0) / total
    var = np.stack([np.asarray(p["std"], dtype=np.float64) ** 2 for p in parts])
    pooled = ((var + (means - mean) ** 2) * w).sum(0) / total
    out: dict[str, list] = {}
    for k in keys:
        if k == "min":
            out[k] = np.min([np.asarray(p[k], dtype=np.float64) for p in parts], axis=0).tolist()
        elif k == "max":
            out[k] = np.max([np.asarray(p[k], dtype=np.float64) for p in parts], axis=0).tolist()
        elif k == "mean":
            out[k] = mean.tolist()
        elif k == "std":
            out[k] = np.sqrt(pooled).tolist()
        elif k == "count":
            out[k] = [int(total)]
        else:  # quantiles (and any other stat): count-weighted average
            vals = np.stack([np.asarray(p[k], dtype=np.float64) for p in parts])
            out[k] = ((vals * w).sum(0) / total).tolist()
    return out


def merge_image_stats(parts: list[dict]) -> dict[str, list]:
    """Aggregate per-episode `image_stats` (kept name; the same rules as `aggregate_stats`)."""
    return aggregate_stats(parts)
