"""Frame preprocessing shared by the encoders (torch only, runs on the encoder's device)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from pvi_pipeline.encoders.spec import Preprocessing
from pvi_pipeline.errors import UserError


def as_uint8_tensor(x: torch.Tensor | np.ndarray, ndim: int, layout: str, field: str) -> torch.Tensor:
    """Check that `x` is uint8 with `ndim` dims and 3 channels last; numpy is wrapped without a copy."""
    if isinstance(x, np.ndarray):
        x = torch.from_numpy(x)
    if not isinstance(x, torch.Tensor):
        raise UserError(f"{field}: expected a uint8 tensor {layout}, got {type(x).__name__}")
    if x.dtype != torch.uint8 or x.ndim != ndim or x.shape[-1] != 3:
        raise UserError(
            f"{field}: expected uint8 {layout} with 3 channels last, got {x.dtype} {tuple(x.shape)}"
        )
    return x


def resized_size(height: int, width: int, short_side: int) -> tuple[int, int]:
    """(H', W') with the short side set to `short_side`, the long side scaled and truncated
    (torchvision's `Resize(int)` rule): 480x640 -> 438x584."""
    if height <= width:
        return short_side, int(short_side * width / height)
    return int(short_side * height / width), short_side


def center_crop_box(height: int, width: int, crop: int) -> tuple[int, int]:
    """Top-left corner of a centered crop (torchvision's rounding): 438x584 -> (27, 100)."""
    if height < crop or width < crop:
        raise UserError(f"frames: {height}x{width} is smaller than the {crop} px crop after resizing")
    return int(round((height - crop) / 2.0)), int(round((width - crop) / 2.0))


def preprocess(frames: torch.Tensor, p: Preprocessing) -> torch.Tensor:
    """uint8 [N, H, W, 3] -> float32 [N, 3, crop, crop], normalized.

    resize (short side to `p.short_side`, or the whole frame to a square) -> center crop ->
    float [0, 1] -> (x - mean) / std, one resize call for all N images. The normalization is
    computed as x * (1 / (255 std)) - mean / std (within 1e-6 of the two-step form).

    With `p.resize_dtype == "uint8"` the resize runs on the uint8 frames, as transformers' video
    processors (torchvision) do: on CPU torch's native uint8 antialiased kernel (about 10x faster
    than resizing float frames), on CUDA a float resize rounded back onto the uint8 grid. It
    differs from a float resize by at most one uint8 step (1 / 255; fixed-point rounding). "float" resizes floats.
    """
    n, h, w, _ = frames.shape
    x = frames.permute(0, 3, 1, 2)  # [N, 3, H, W], a channels-last view (no copy)
    size = (p.crop, p.crop) if p.mode == "resize_square" else resized_size(h, w, p.short_side)
    if size != (h, w):
        kwargs = dict(size=size, mode=p.interpolation, align_corners=False, antialias=p.antialias)
        if p.resize_dtype == "uint8" and x.device.type == "cpu":
            x = F.interpolate(x, **kwargs)
        elif p.resize_dtype == "uint8":
            x = F.interpolate(x.float(), **kwargs).round_().clamp_(0, 255)
        else:
            x = F.interpolate(x.float(), **kwargs)
    top, left = center_crop_box(size[0], size[1], p.crop)
    # Made contiguous while still uint8 (4x fewer bytes to reorder than floats), then
    # (x / 255 - mean) / std as one fused pass: x * 1 / (255 std) - mean / std.
    x = x[:, :, top : top + p.crop, left : left + p.crop].contiguous()  # [N, 3, crop, crop]
    mean = torch.tensor(p.mean, dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor(p.std, dtype=torch.float64).view(1, 3, 1, 1)
    shift = (-mean / std).to(device=x.device, dtype=torch.float32)
    scale = (1.0 / (255.0 * std)).to(device=x.device, dtype=torch.float32)
    return torch.addcmul(shift, x.float(), scale)


def pool_patch_grid(tokens: torch.Tensor, grid: int, pool: int) -> torch.Tensor:
    """Average-pool each frame's patch grid by `pool` x `pool`.

    tokens [N, slots * grid * grid, D] (row-major patches per slot) ->
    [N, slots * (grid // pool)^2, D]. pool == 1 returns the input.
    """
    if pool == 1:
        return tokens
    n, length, d = tokens.shape
    slots = length // (grid * grid)
    x = tokens.reshape(n * slots, grid, grid, d).permute(0, 3, 1, 2)  # [N·slots, D, g, g]
    x = F.avg_pool2d(x, kernel_size=pool, stride=pool)  # [N·slots, D, g/p, g/p]
    return x.permute(0, 2, 3, 1).reshape(n, -1, d)
