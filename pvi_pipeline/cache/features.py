"""`extract_episode_features`: one decoded episode -> every per-sample array of the cache.

This is the one function that turns frames into cached features; `extract` calls it per work
unit and the eval-parity tests call it to check that online features equal cached ones. Windows
are index arithmetic over the episode's already decoded frames (each frame decoded once).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from pvi_pipeline.data.episode import Episode
from pvi_pipeline.schemas.cache import VLM_FEATURE
from pvi_pipeline.schemas.keys import VIEWS


def episode_views(episode: Episode) -> list[str]:
    """Views in the canonical stacking order (schemas.keys.VIEWS first, then any others)."""
    known = [v for v in VIEWS if v in episode.frames]
    return known + [v for v in episode.frames if v not in known]


def anchors(num_frames: int, anchor_stride: int) -> np.ndarray:
    """Anchor frames of an episode: 0, K, 2K, ... < num_frames (int64)."""
    return np.arange(0, num_frames, anchor_stride, dtype=np.int64)


def to_stored(tensor) -> np.ndarray:
    """torch tensor -> numpy in the stored dtype (bfloat16 as its uint16 bits; no value cast)."""
    import torch

    tensor = tensor.detach().cpu()
    if tensor.dtype == torch.bfloat16:
        return tensor.view(torch.int16).numpy().view(np.uint16)
    return tensor.numpy()


def _check_episode(episode: Episode) -> None:
    from pvi_pipeline.data.lerobot import DatasetError

    n = len(episode)
    where = episode.source or "<episode>"
    if len(episode.action) != n:
        raise DatasetError(where, episode.index, "action", f"{len(episode.action)} actions for {n} states")
    if len(episode.timestamp) != n:
        raise DatasetError(
            where, episode.index, "timestamp", f"{len(episode.timestamp)} timestamps for {n} states"
        )
    for view, frames in episode.frames.items():
        if len(frames) != n:
            raise DatasetError(
                where, episode.index, f"observation.images.{view}", f"{len(frames)} frames for {n} states"
            )
    for field, x in (("observation.state", episode.state), ("action", episode.action)):
        bad = ~np.isfinite(x)
        if bad.any():
            frame = int(np.argwhere(bad)[0][0])
            raise DatasetError(where, episode.index, field, f"NaN or inf at frame {frame}")


def _check_finite(x, episode: Episode, field: str, first_anchor: int) -> None:
    import torch

    if not bool(torch.isfinite(x).all()):
        from pvi_pipeline.data.lerobot import DatasetError

        row = int(torch.nonzero(~torch.isfinite(x).flatten(1).all(1))[0][0])
        raise DatasetError(
            episode.source or "<episode>",
            episode.index,
            field,
            f"encoder output has NaN or inf for the sample at anchor frame {first_anchor + row}",
        )


def extract_episode_features(
    episode: Episode,
    encoders: list[Any],
    vlm: Any | None,
    window_spec: Any,
    anchor_stride: int = 1,
    *,
    batch_size: int = 16,
    timings: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """All per-sample arrays of one episode, in the cache's stored dtypes.

    encoders: loaded frozen encoders (`encoders.load_encoder`); vlm: `encoders.load_vlm` or None.
    window_spec: `data.windows.WindowSpec`. Samples are anchored at frames 0, K, 2K, ...
    Returns (n = number of anchors):
        <enc.name>    [n, N, d_E]   encoder tokens (float32, or bf16 as uint16 bits)
        vl_embs       [n, S, D]     VLM embeddings of the anchor frame + instruction (if vlm)
        vl_mask       [n, S] bool
        state         [n, S_dim] float32 (raw; the loader normalizes with the cache stats)
        action        [n, horizon, A] float32, action_mask [n, horizon] bool
        episode_index, frame_index, task_index  [n] int64
    `timings` (optional) accumulates "encode_s" (time inside encoder/VLM forwards) and
    "total_s". Raises DatasetError (episode, file, field) on mismatched lengths or NaN/inf.
    """
    import torch

    from pvi_pipeline.data.windows import action_chunk, window_frame_indices

    start = time.perf_counter()
    _check_episode(episode)
    views = episode_views(episode)
    frames = np.stack([episode.frames[v] for v in views], axis=1)  # [T_ep, V, H, W, 3]
    ts = episode.timestamp
    anchor = anchors(len(episode), anchor_stride)
    windows = np.stack([window_frame_indices(ts, int(t), window_spec) for t in anchor])  # [n, T]
    chunks = [action_chunk(episode.action, int(t), window_spec.action_horizon) for t in anchor]

    outputs: dict[str, list[np.ndarray]] = {enc.name: [] for enc in encoders}
    if vlm is not None:
        outputs[VLM_FEATURE], outputs["vl_mask"] = [], []
    encode_s = 0.0
    for lo in range(0, len(anchor), batch_size):
        idx = windows[lo : lo + batch_size]  # [B, T]
        clip = torch.from_numpy(
            np.ascontiguousarray(frames[idx].transpose(0, 2, 1, 3, 4, 5))
        )  # [B, V, T, H, W, 3]
        for enc in encoders:
            t0 = time.perf_counter()
            out = enc.encode(clip)  # [B, N, d_E]
            encode_s += time.perf_counter() - t0
            _check_finite(out, episode, enc.name, int(anchor[lo]))
            outputs[enc.name].append(to_stored(out))
        if vlm is not None:
            current = torch.from_numpy(
                np.ascontiguousarray(frames[anchor[lo : lo + batch_size]])
            )  # [B, V, H, W, 3]
            t0 = time.perf_counter()
            emb, mask = vlm.encode(current, [episode.task] * len(current))  # [B, S, D], [B, S]
            encode_s += time.perf_counter() - t0
            _check_finite(emb, episode, VLM_FEATURE, int(anchor[lo]))
            outputs[VLM_FEATURE].append(to_stored(emb))
            outputs["vl_mask"].append(mask.cpu().numpy().astype(bool))

    n = len(anchor)
    result = {name: np.concatenate(parts) for name, parts in outputs.items()}
    result["state"] = np.ascontiguousarray(episode.state[anchor], dtype=np.float32)
    result["action"] = np.stack([c for c, _ in chunks]).astype(np.float32)
    result["action_mask"] = np.stack([m for _, m in chunks]).astype(bool)
    result["episode_index"] = np.full(n, episode.index, dtype=np.int64)
    result["frame_index"] = anchor
    result["task_index"] = np.full(n, episode.task_index, dtype=np.int64)
    if timings is not None:
        timings["encode_s"] = timings.get("encode_s", 0.0) + encode_s
        timings["total_s"] = timings.get("total_s", 0.0) + time.perf_counter() - start
    return result
