"""Frozen DINOv2 image encoder (transformers `Dinov2Model` / `Dinov2WithRegistersModel`).

Paper setting (PVI appendix): the window is preprocessed exactly as for V-JEPA2 (short side 438,
center crop 384, ImageNet mean/std), then only the LAST frame (the current one) of each view is
encoded: [B·V, C, 384, 384] -> last hidden state without the CLS token (and without register
tokens for the -reg variant) -> [B·V, N, 1536] -> [B, V·N, 1536].

We follow the paper rather than the HF `dinov2-giant` preprocessor config (short side 256,
center crop 224, bicubic), so both encoders see the same pixels. With patch 14, the 384 crop
gives a 27 x 27 grid (N = 729; the convolution ignores the last 6 pixel rows/columns) and
`Dinov2Model` interpolates its 37 x 37 position embeddings (image_size 518) to 27 x 27.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from pvi_pipeline.encoders.base import FrozenEncoder
from pvi_pipeline.encoders.preprocessing import pool_patch_grid
from pvi_pipeline.encoders.spec import EncoderSpec

# Crop used for DINOv2 when a config does not say otherwise: the paper's 384.
PAPER_CROP = 384


class DINOv2Encoder(FrozenEncoder):
    name = "dinov2"
    model_types = ("dinov2", "dinov2_with_registers")
    frames = "last"

    @classmethod
    def make_spec(cls, config: dict[str, Any], **fields: Any) -> EncoderSpec:
        # `pvi_crop_size` is written by our tiny presets; real checkpoints use the paper's 384.
        return cls._spec(config, int(config.get("pvi_crop_size", PAPER_CROP)), 1, **fields)

    @staticmethod
    def _model_class(model_type: str):
        from transformers import Dinov2Model, Dinov2WithRegistersModel

        return Dinov2WithRegistersModel if model_type == "dinov2_with_registers" else Dinov2Model

    @classmethod
    def load_model(cls, folder: Path, dtype: torch.dtype) -> nn.Module:
        from transformers import AutoConfig

        model_type = AutoConfig.from_pretrained(folder).model_type
        return cls._model_class(model_type).from_pretrained(folder, dtype=dtype)

    @classmethod
    def build_meta_model(cls, config: dict[str, Any]) -> nn.Module:
        model_cls = cls._model_class(config["model_type"])
        with torch.device("meta"):
            return model_cls(model_cls.config_class.from_dict(config))

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        b, v = x.shape[:2]
        p, spec = self.spec.preprocessing, self.spec
        x = x[:, :, -1].reshape(b * v, 3, p.crop, p.crop)  # current frame only: [B·V, 3, crop, crop]
        hidden = self.model(pixel_values=x.to(self.input_dtype)).last_hidden_state  # [B·V, 1 + R + g², d]
        skip = 1 + int(getattr(self.model.config, "num_register_tokens", 0))  # CLS + registers
        tokens = pool_patch_grid(hidden[:, skip:], p.crop // spec.patch_size, spec.pool)  # [B·V, N, d]
        return tokens.reshape(b, -1, spec.width)  # [B, V·N, d]
