"""`extract_episode_features`: one decoded episode -> every per-sample array of the cache.

This is the one function that turns frames into cached features; the eval-parity tests call it
to check that online features equal cached ones. It runs in two steps that `extract` puts on two
threads: `prepare_episode` (checks, windows, every frame preprocessed once; on the I/O thread,
a few large torch ops that overlap the model forwards) and `encode_prepared` (windows gathered
from the preprocessed frames, model forwards; on the encoder thread). Windows are index
arithmetic over the episode's already decoded frames (each frame decoded once).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pvi_pipeline.data.episode import Episode
from pvi_pipeline.schemas.cache import ENV_STATE_FEATURE, VLM_FEATURE
from pvi_pipeline.schemas.keys import OBS_ENV_STATE, view_order


def episode_views(episode: Episode) -> list[str]:
    """The episode's views in the canonical stacking order (`schemas.keys.view_order`)."""
    return view_order(episode.frames)


def _frames_seen(enc: Any, windows: np.ndarray) -> np.ndarray:
    """The frame indices an encoder sees per sample: the whole window, or its last frame."""
    return windows[:, -1:] if enc.spec.frames == "last" else windows


class _PreprocessedEpisode:
    """Every frame an encoder needs, preprocessed once, and windows gathered from them.

    Encoders with the same preprocessing on the same device share one tensor (V-JEPA2 and DINOv2
    both crop 384 px in the paper). A frame is in up to T windows, so preprocessing it once and
    gathering windows of preprocessed frames does 1/T of the work of preprocessing every window;
    the values equal `enc.encode(clip)` (per-frame ops, batch-independent). Windows are gathered
    with one `index_select` into a buffer reused across batches: a fresh 19 MB tensor per batch
    costs 7x more than the copy itself in page faults.
    Memory: the frames of one episode in the models' input dtype, e.g. 300 frames x 3 views at
    384 px = 0.8 GB in bf16 (1.6 GB in float32).
    """

    def __init__(self, encoders: list[Any], per_view: list[np.ndarray], windows: np.ndarray):
        import torch

        groups: dict[tuple[Any, str], list[Any]] = {}
        for enc in encoders:
            groups.setdefault((enc.spec.preprocessing, str(enc.device)), []).append(enc)
        self._flat: dict[str, Any] = {}  # encoder name -> float [V·F, 3, c, c]
        self._index: dict[str, Any] = {}  # encoder name -> int64 [n, V, T'] rows of _flat
        self._buffers: dict[str, Any] = {}
        views = len(per_view)
        for members in groups.values():
            ids = np.unique(np.concatenate([_frames_seen(e, windows).ravel() for e in members]))
            frames = torch.from_numpy(np.stack([f[ids] for f in per_view]))  # [V, F, H, W, 3]
            flat = members[0].preprocess(frames.flatten(0, 1))  # [V·F, 3, c, c]
            dtypes = {e.input_dtype for e in members}
            if len(dtypes) == 1:  # the forward's own cast, done once here: half the memory in bf16
                flat = flat.to(dtypes.pop())
            for enc in members:
                rows = (
                    np.arange(views)[None, :, None] * len(ids)
                    + np.searchsorted(ids, _frames_seen(enc, windows))[:, None, :]
                )
                self._flat[enc.name] = flat
                self._index[enc.name] = torch.from_numpy(rows).to(flat.device)

    def windows(self, enc: Any, lo: int, hi: int):
        """Samples lo:hi as float [B, V, T', 3, c, c] (a view of a reused buffer: valid until the next call)."""
        import torch

        flat, index = self._flat[enc.name], self._index[enc.name][lo:hi]
        rows = index.numel()
        buffer = self._buffers.get(enc.name)
        if buffer is None or len(buffer) < rows:
            buffer = self._buffers[enc.name] = flat.new_empty((rows, *flat.shape[1:]))
        out = buffer[:rows]
        torch.index_select(flat, 0, index.flatten(), out=out)
        return out.view(*index.shape, *flat.shape[1:])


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
    if episode.env_state is not None and len(episode.env_state) != n:
        raise DatasetError(
            where, episode.index, OBS_ENV_STATE, f"{len(episode.env_state)} rows for {n} states"
        )
    vectors = [("observation.state", episode.state), ("action", episode.action)]
    if episode.env_state is not None:
        vectors.append((OBS_ENV_STATE, episode.env_state))
    for field, x in vectors:
        bad = ~np.isfinite(x)
        if bad.any():
            frame = int(np.argwhere(bad)[0][0])
            raise DatasetError(where, episode.index, field, f"NaN or inf at frame {frame}")


def _checked(x, episode: Episode, field: str, anchors: np.ndarray) -> np.ndarray:
    """`to_stored(x)`, or a DatasetError naming the first sample (by anchor frame) whose output holds
    NaN, inf or a value the cache loader would refuse (beyond ±VALUE_LIMIT)."""
    from pvi_pipeline.cache.integrity import VALUE_LIMIT, bad_rows

    block = to_stored(x)
    bad = bad_rows(block, str(x.dtype).removeprefix("torch."))
    if len(bad):
        from pvi_pipeline.data.lerobot import DatasetError

        raise DatasetError(
            episode.source or "<episode>",
            episode.index,
            field,
            f"encoder output has NaN, inf or values beyond +-{VALUE_LIMIT:g} for the sample at anchor "
            f"frame {int(anchors[bad[0]])}",
        )
    return block


@dataclass
class PreparedEpisode:
    """An episode ready for the model forwards (`prepare_episode`)."""

    episode: Episode
    anchor: np.ndarray  # [n] anchor frames
    frames: _PreprocessedEpisode  # the encoders' preprocessed frames
    vlm_pixels: Any | None  # float [n, V, 3, s, s]: the VLM's preprocessed anchor frames
    small: dict[str, np.ndarray]  # state, action, action_mask, episode/frame/task_index (+ environment_state)
    prepare_s: float = 0.0


def prepare_episode(
    episode: Episode, encoders: list[Any], vlm: Any | None, window_spec: Any, anchor_stride: int = 1
) -> PreparedEpisode:
    """Check the episode, index its windows and preprocess every frame the models need once.

    Raises DatasetError (episode, file, field) on mismatched lengths or NaN/inf in state/action.
    Memory: the models' inputs for one episode, in their dtype (see `_PreprocessedEpisode`)."""
    from pvi_pipeline.data.windows import action_chunk, window_frame_indices

    start = time.perf_counter()
    _check_episode(episode)
    per_view = [episode.frames[v] for v in episode_views(episode)]  # V x [T_ep, H, W, 3]
    anchor = anchors(len(episode), anchor_stride)
    windows = np.stack(
        [window_frame_indices(episode.timestamp, int(t), window_spec) for t in anchor]
    )  # [n, T]
    chunks = [action_chunk(episode.action, int(t), window_spec.action_horizon) for t in anchor]
    vlm_pixels = None
    if vlm is not None:
        import torch

        current = torch.from_numpy(np.stack([f[anchor] for f in per_view], axis=1))  # [n, V, H, W, 3]
        vlm_pixels = vlm.preprocess(current.flatten(0, 1)).unflatten(0, current.shape[:2]).to(vlm.input_dtype)
    n = len(anchor)
    small = {
        "state": np.ascontiguousarray(episode.state[anchor], dtype=np.float32),
        "action": np.stack([c for c, _ in chunks]).astype(np.float32),
        "action_mask": np.stack([m for _, m in chunks]).astype(bool),
        "episode_index": np.full(n, episode.index, dtype=np.int64),
        "frame_index": anchor,
        "task_index": np.full(n, episode.task_index, dtype=np.int64),
    }
    if episode.env_state is not None:  # the object poses at the anchor frame, raw like state
        small[ENV_STATE_FEATURE] = np.ascontiguousarray(episode.env_state[anchor], dtype=np.float32)
    frames = _PreprocessedEpisode(encoders, per_view, windows)
    return PreparedEpisode(episode, anchor, frames, vlm_pixels, small, time.perf_counter() - start)


def encode_prepared(
    prepared: PreparedEpisode,
    encoders: list[Any],
    vlm: Any | None,
    *,
    batch_size: int = 16,
    timings: dict[str, float] | None = None,
    sink: Callable[[str, int, np.ndarray], None] | None = None,
) -> dict[str, np.ndarray]:
    """The model forwards over a prepared episode, batch by batch; see `extract_episode_features`.

    `timings` (optional) accumulates seconds: "encode_<name>_s" per model forward, "encode_s"
    their sum, "gather_s" (windows of preprocessed frames) and "total_s" (this call)."""
    start = time.perf_counter()
    episode, anchor = prepared.episode, prepared.anchor
    outputs: dict[str, list[np.ndarray]] = {enc.name: [] for enc in encoders}
    if vlm is not None:
        outputs[VLM_FEATURE], outputs["vl_mask"] = [], []
    spent: dict[str, float] = {"gather_s": 0.0}

    def timed(key: str, fn, *args):
        t0 = time.perf_counter()
        out = fn(*args)
        spent[key] = spent.get(key, 0.0) + time.perf_counter() - t0
        return out

    def emit(name: str, lo: int, block: np.ndarray) -> None:
        if sink is not None:
            sink(name, lo, block)
        else:
            outputs[name].append(block)

    for lo in range(0, len(anchor), batch_size):
        hi = min(lo + batch_size, len(anchor))
        for enc in encoders:
            x = timed("gather_s", prepared.frames.windows, enc, lo, hi)  # [B, V, T', 3, c, c]
            out = timed(f"encode_{enc.name}_s", enc.encode_preprocessed, x)  # [B, N, d_E]
            emit(enc.name, lo, _checked(out, episode, enc.name, anchor[lo:hi]))
        if vlm is not None:
            pixels = prepared.vlm_pixels[lo:hi]  # [B, V, 3, s, s]
            emb, mask = timed(
                f"encode_{VLM_FEATURE}_s", vlm.encode_preprocessed, pixels, [episode.task] * (hi - lo)
            )
            emit(VLM_FEATURE, lo, _checked(emb, episode, VLM_FEATURE, anchor[lo:hi]))  # [B, S, D]
            outputs["vl_mask"].append(mask.cpu().numpy().astype(bool))  # [B, S]

    result = {name: np.concatenate(parts) for name, parts in outputs.items() if parts} | prepared.small
    if timings is not None:
        spent["encode_s"] = sum(v for k, v in spent.items() if k.startswith("encode_"))
        spent["total_s"] = time.perf_counter() - start
        for k, v in spent.items():
            timings[k] = timings.get(k, 0.0) + v
    return result


def extract_episode_features(
    episode: Episode,
    encoders: list[Any],
    vlm: Any | None,
    window_spec: Any,
    anchor_stride: int = 1,
    *,
    batch_size: int = 16,
    timings: dict[str, float] | None = None,
    sink: Callable[[str, int, np.ndarray], None] | None = None,
) -> dict[str, np.ndarray]:
    """All per-sample arrays of one episode, in the cache's stored dtypes.

    encoders: loaded frozen encoders (`encoders.load_encoder`); vlm: `encoders.load_vlm` or None.
    window_spec: `data.windows.WindowSpec`. Samples are anchored at frames 0, K, 2K, ...
    Returns (n = number of anchors):
        <enc.name>    [n, N, d_E]   encoder tokens (float32, or bf16 as uint16 bits)
        vl_embs       [n, S, D]     VLM embeddings of the anchor frame + instruction (if vlm)
        vl_mask       [n, S] bool
        state         [n, S_dim] float32 (raw; the loader normalizes with the cache stats)
        environment_state [n, E] float32 (raw), only when the episode has `env_state`
        action        [n, horizon, A] float32, action_mask [n, horizon] bool
        episode_index, frame_index, task_index  [n] int64
    With `sink`, the large outputs (encoder tokens, vl_embs) are handed to
    `sink(name, first_sample, block)` batch by batch as they are computed (so a writer can store
    them while the next batch encodes) and left out of the returned dict.
    `timings` (optional) accumulates seconds: "prepare_s" (`prepare_episode`: checks, windows,
    preprocessing), the model forwards as "encode_<name>_s" and their sum "encode_s",
    "gather_s" and "total_s". Raises DatasetError (episode, file, field) on mismatched lengths
    or NaN/inf.
    """
    prepared = prepare_episode(episode, encoders, vlm, window_spec, anchor_stride)
    if timings is not None:
        timings["prepare_s"] = timings.get("prepare_s", 0.0) + prepared.prepare_s
    return encode_prepared(prepared, encoders, vlm, batch_size=batch_size, timings=timings, sink=sink)
