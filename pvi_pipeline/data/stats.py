"""Normalization statistics and min-max scaling to [-1, 1] (GR00T N1.5's state/action convention).

Works on numpy arrays and torch tensors alike; stats are plain dicts of lists so they travel in
JSON (LeRobot `meta/stats.json`, cache attributes, run configs).
"""

from __future__ import annotations

import numpy as np

STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")


def compute_stats(x) -> dict[str, list[float]]:
    """Per-dimension statistics of x [N, D]: mean, std, min, max, q01, q99 (lists of D floats).

    Also returns `count` ([N]) as LeRobot's stats.json does.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"compute_stats expects a non-empty [N, D] array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("compute_stats: input has NaN or inf values")
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "q01": q01.tolist(),
        "q99": q99.tolist(),
        "count": [int(x.shape[0])],
    }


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


def image_stats(frames: np.ndarray, max_frames: int = 16) -> dict[str, list]:
    """Per-channel stats of uint8 frames [T, H, W, 3] scaled to [0, 1], shaped [3, 1, 1] as LeRobot
    stores image stats. Uses up to `max_frames` evenly spaced frames (LeRobot also subsamples)."""
    idx = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)
    px = frames[idx].reshape(-1, 3).astype(np.float64) / 255.0

    def chw(v):
        return np.asarray(v).reshape(3, 1, 1).tolist()

    return {
        "mean": chw(px.mean(0)),
        "std": chw(px.std(0)),
        "min": chw(px.min(0)),
        "max": chw(px.max(0)),
        "count": [int(len(idx))],
    }


def merge_image_stats(parts: list[dict]) -> dict[str, list]:
    """Aggregate per-episode `image_stats` (count-weighted mean, pooled variance)."""
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
    means = np.stack([np.asarray(p["mean"]) for p in parts])
    var = np.stack([np.asarray(p["std"]) ** 2 for p in parts])
    w = counts[:, None, None, None] / counts.sum()
    mean = (w * means).sum(0)
    pooled = (w * (var + (means - mean) ** 2)).sum(0)
    return {
        "mean": mean.tolist(),
        "std": np.sqrt(pooled).tolist(),
        "min": np.min([np.asarray(p["min"]) for p in parts], axis=0).tolist(),
        "max": np.max([np.asarray(p["max"]) for p in parts], axis=0).tolist(),
        "count": [int(counts.sum())],
    }
