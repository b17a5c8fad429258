"""Frozen V-JEPA2 video encoder (transformers `VJEPA2Model`, encoder only).

Paper setting (PVI appendix): frames [B, V, T, 480, 640, 3] -> float [0, 1] -> short side 438 ->
center crop 384 -> ImageNet mean/std -> [B·V, C, T, 384, 384] -> ViT-g/16 (tubelet 2) ->
patch tokens [B·V, N, 1408] with N = (T / 2) · 24 · 24 = 288 · T -> returned as [B, V·N, 1408].

transformers' `VJEPA2Embeddings` takes `pixel_values_videos` as [B·V, T, C, H, W] and permutes it
to the original [B·V, C, T, H, W] itself, so frames are passed in T, C order. Only
`VJEPA2Model.encoder` is kept: the predictor (a training-time module) never runs and is dropped
after loading to free its memory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from pvi_pipeline.encoders.base import FrozenEncoder
from pvi_pipeline.encoders.preprocessing import pool_patch_grid
from pvi_pipeline.encoders.spec import EncoderSpec
from pvi_pipeline.errors import UserError


class VJEPA2Encoder(FrozenEncoder):
    name = "vjepa2"
    model_types = ("vjepa2",)
    frames = "window"

    @classmethod
    def make_spec(cls, config: dict[str, Any], **fields: Any) -> EncoderSpec:
        return cls._spec(config, int(config["crop_size"]), int(config["tubelet_size"]), **fields)

    @classmethod
    def check_options(cls, pool: int, last_tubelet_only: bool) -> None:
        if pool < 1:
            raise UserError(f"encoder option pool: must be >= 1, got {pool}")

    @classmethod
    def load_model(cls, folder: Path, dtype: torch.dtype) -> nn.Module:
        from transformers import VJEPA2Model

        model = VJEPA2Model.from_pretrained(folder, dtype=dtype)
        return model.encoder  # VJEPA2Encoder: embeddings, layers, final layernorm

    @classmethod
    def build_meta_model(cls, config: dict[str, Any]) -> nn.Module:
        from transformers import VJEPA2Config, VJEPA2Model

        with torch.device("meta"):
            return VJEPA2Model(VJEPA2Config.from_dict(config)).encoder

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        b, v, t = x.shape[:3]
        p, spec = self.spec.preprocessing, self.spec
        x = x.reshape(b * v, t, 3, p.crop, p.crop)  # [B·V, T, C, H, W] (HF layout)
        tokens = self.model(
            pixel_values_videos=x.to(self.input_dtype)
        ).last_hidden_state  # [B·V, slots·g², d]
        grid = p.crop // spec.patch_size
        if spec.last_tubelet_only:
            # The newest tubelet's tokens; they attended over the whole window.
            tokens = tokens[:, -grid * grid :]
        tokens = pool_patch_grid(tokens, grid, spec.pool)  # [B·V, N, d]
        return tokens.reshape(b, -1, spec.width)  # [B, V·N, d]
