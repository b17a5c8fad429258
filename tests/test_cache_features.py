"""extract_episode_features: each frame preprocessed once, windows gathered right, any batch size."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _extract_fixtures import make_dataset

from pvi_pipeline.cache.features import (
    encode_prepared,
    episode_views,
    extract_episode_features,
    prepare_episode,
)
from pvi_pipeline.data.lerobot import load_episode
from pvi_pipeline.data.windows import WindowSpec, window_frame_indices
from pvi_pipeline.encoders import load_encoder, load_vlm


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    home = tmp_path_factory.mktemp("pvi_home")
    return [load_encoder("vjepa2-tiny", home=home), load_encoder("dinov2-tiny", home=home)], load_vlm(
        "vlm-tiny", home=home
    )


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("ds") / "ds", episodes=1, length=30)
    return load_episode(root, 0)


def _count_frames(model, counts, key):
    original = model.preprocess

    def counted(frames):
        counts[key] = counts.get(key, 0) + len(frames)
        return original(frames)

    return counted


def test_encoders_with_equal_preprocessing_share_one_pass(models, episode, monkeypatch):
    encoders, vlm = models
    vjepa2, dinov2 = encoders
    assert vjepa2.spec.preprocessing == dinov2.spec.preprocessing  # the tiny presets crop alike
    counts: dict[str, int] = {}
    for model, key in ((vjepa2, "vjepa2"), (dinov2, "dinov2"), (vlm, "vlm")):
        monkeypatch.setattr(model, "preprocess", _count_frames(model, counts, key))
    window = WindowSpec(num_frames=4)
    prepared = prepare_episode(episode, encoders, vlm, window, anchor_stride=1)
    views = len(episode_views(episode))
    seen = np.unique([window_frame_indices(episode.timestamp, t, window) for t in range(len(episode))])
    # every frame any window uses, once per view; DINOv2's (the anchors) are among them
    assert counts == {"vjepa2": views * len(seen), "vlm": views * len(episode)}
    assert tuple(prepared.vlm_pixels.shape[:2]) == (len(episode), views)


@pytest.mark.parametrize("batch_size", [1, 4, 64])
def test_features_equal_encoding_each_window_whatever_the_batch(models, episode, batch_size):
    """Windows come from one reused gather buffer and a partial last batch: every sample must
    still equal the encoders run on that window's own clip."""
    encoders, vlm = models
    window = WindowSpec(num_frames=4)
    out = extract_episode_features(episode, encoders, vlm, window, anchor_stride=3, batch_size=batch_size)
    per_view = [episode.frames[v] for v in episode_views(episode)]
    anchors = out["frame_index"]
    assert len(anchors) == 10 and out["vl_mask"].shape[0] == 10
    for i, t in enumerate(anchors):
        idx = window_frame_indices(episode.timestamp, int(t), window)
        clip = torch.from_numpy(np.stack([f[idx] for f in per_view])[None])  # [1, V, T, H, W, 3]
        for enc in encoders:
            np.testing.assert_allclose(out[enc.name][i], enc.encode(clip)[0].numpy(), rtol=1e-4, atol=1e-5)
        emb, mask = vlm.encode(clip[:, :, -1], [episode.task])
        np.testing.assert_allclose(out["vl_embs"][i], emb[0].numpy(), rtol=1e-4, atol=1e-5)
        assert np.array_equal(out["vl_mask"][i], mask[0].numpy())


def test_prepare_then_encode_is_the_one_call(models, episode):
    encoders, vlm = models
    window = WindowSpec(num_frames=2)
    whole = extract_episode_features(episode, encoders, vlm, window, anchor_stride=2, batch_size=5)
    blocks: list[tuple[str, int, np.ndarray]] = []
    prepared = prepare_episode(episode, encoders, vlm, window, anchor_stride=2)
    rest = encode_prepared(prepared, encoders, vlm, batch_size=5, sink=lambda *b: blocks.append(b))
    assert set(rest) == set(whole) - {"vjepa2", "dinov2", "vl_embs"}
    for name in ("vjepa2", "dinov2", "vl_embs"):
        streamed = np.concatenate([b for n, lo, b in sorted(blocks, key=lambda b: b[1]) if n == name])
        assert np.array_equal(streamed, whole[name]), name
    for name, value in rest.items():
        assert np.array_equal(value, whole[name]), name


def test_bf16_models_keep_their_inputs_in_bf16_with_the_same_values(tmp_path, episode):
    """Preprocessed frames are stored in the models' input dtype (half the memory in bf16): the
    cast the forward does anyway, done once, so batch-of-one features equal `encode` bitwise."""
    bf16 = torch.bfloat16
    encoders = [load_encoder(n, home=tmp_path, dtype=bf16) for n in ("vjepa2-tiny", "dinov2-tiny")]
    vlm = load_vlm("vlm-tiny", home=tmp_path, dtype=bf16)
    window = WindowSpec(num_frames=2)
    prepared = prepare_episode(episode, encoders, vlm, window, anchor_stride=7)
    assert prepared.vlm_pixels.dtype == bf16
    assert prepared.frames.windows(encoders[0], 0, 2).dtype == bf16
    out = encode_prepared(prepared, encoders, vlm, batch_size=1)
    per_view = [episode.frames[v] for v in episode_views(episode)]
    for i, t in enumerate(out["frame_index"]):
        idx = window_frame_indices(episode.timestamp, int(t), window)
        clip = torch.from_numpy(np.stack([f[idx] for f in per_view])[None])
        for enc in encoders:
            assert np.array_equal(
                out[enc.name][i], enc.encode(clip)[0].view(torch.int16).numpy().view(np.uint16)
            )
        emb, _ = vlm.encode(clip[:, :, -1], [episode.task])
        assert np.array_equal(out["vl_embs"][i], emb[0].view(torch.int16).numpy().view(np.uint16))
