"""Preprocessing: resize rule, center crop, normalization, patch-grid pooling."""

import numpy as np
import pytest
import torch

from pvi_pipeline.encoders.preprocessing import (
    as_uint8_tensor,
    center_crop_box,
    pool_patch_grid,
    preprocess,
    resized_size,
)
from pvi_pipeline.encoders.spec import IMAGENET_MEAN, IMAGENET_STD, Preprocessing, short_side_for_crop
from pvi_pipeline.errors import UserError


def test_paper_geometry_480x640_to_384():
    assert short_side_for_crop(384) == 438
    assert resized_size(480, 640, 438) == (438, 584)
    assert resized_size(640, 480, 438) == (584, 438)
    assert center_crop_box(438, 584, 384) == (27, 100)
    frames = torch.randint(0, 256, (2, 480, 640, 3), dtype=torch.uint8)
    out = preprocess(frames, Preprocessing(short_side=438, crop=384))
    assert out.shape == (2, 3, 384, 384) and out.dtype == torch.float32


def test_tiny_geometry():
    assert short_side_for_crop(64) == 73
    out = preprocess(torch.zeros(5, 480, 640, 3, dtype=torch.uint8), Preprocessing(short_side=73, crop=64))
    assert out.shape == (5, 3, 64, 64)
    square = Preprocessing(short_side=64, crop=64, mode="resize_square")
    assert preprocess(torch.zeros(1, 480, 640, 3, dtype=torch.uint8), square).shape == (1, 3, 64, 64)


def test_crop_without_resize_is_the_centered_slice_normalized():
    # Short side already 438: no interpolation, so the output is exactly the centered 384 window.
    frames = torch.randint(0, 256, (1, 438, 584, 3), dtype=torch.uint8)
    out = preprocess(frames, Preprocessing(short_side=438, crop=384))
    window = frames[0, 27 : 27 + 384, 100 : 100 + 384].permute(2, 0, 1).float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    torch.testing.assert_close(out[0], (window - mean) / std, rtol=0, atol=1e-6)


def test_constant_frame_normalizes_per_channel():
    frames = torch.full((1, 480, 640, 3), 200, dtype=torch.uint8)
    out = preprocess(frames, Preprocessing(short_side=438, crop=384))
    expected = (200 / 255.0 - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    torch.testing.assert_close(out.mean(dim=(0, 2, 3)), expected, rtol=0, atol=1e-5)
    assert out.std(dim=(2, 3)).max() < 1e-5


def test_pool_patch_grid_averages_2x2_blocks_per_slot():
    grid, d = 4, 3
    tokens = torch.arange(2 * 2 * grid * grid * d, dtype=torch.float32).reshape(2, 2 * grid * grid, d)
    pooled = pool_patch_grid(tokens, grid, 2)
    assert pooled.shape == (2, 2 * 4, d)
    g = tokens.reshape(2, 2, grid, grid, d)
    top_left = g[:, :, :2, :2].mean(dim=(2, 3))  # [2, slots, d]
    torch.testing.assert_close(pooled.reshape(2, 2, 4, d)[:, :, 0], top_left)
    bottom_right = g[:, 1, 2:, 2:].mean(dim=(1, 2))
    torch.testing.assert_close(pooled[:, -1], bottom_right)
    assert pool_patch_grid(tokens, grid, 1) is tokens


def test_bad_frames_are_rejected():
    with pytest.raises(UserError, match="uint8"):
        as_uint8_tensor(torch.zeros(1, 2, 2, 3), 4, "[N, H, W, 3]", "frames")
    with pytest.raises(UserError, match="3 channels"):
        as_uint8_tensor(np.zeros((1, 2, 2, 4), np.uint8), 4, "[N, H, W, 3]", "frames")
    with pytest.raises(UserError, match="smaller than"):
        preprocess(torch.zeros(1, 40, 40, 3, dtype=torch.uint8), Preprocessing(short_side=30, crop=64))


def test_uint8_resize_is_the_float_resize_rounded():
    frames = torch.randint(0, 256, (3, 480, 640, 3), dtype=torch.uint8)
    fast = preprocess(frames, Preprocessing(short_side=438, crop=384))
    exact = preprocess(frames, Preprocessing(short_side=438, crop=384, resize_dtype="float"))
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    gap = ((fast - exact) * std).abs() * 255  # back in uint8 units
    assert gap.max() <= 1.01 and gap.mean() < 0.5 and not torch.equal(fast, exact)
