"""The frozen-encoder protocol and the registry of encoder classes by transformers model_type.

A new encoder is one file with a `FrozenEncoder` subclass; defining the class registers it under
its `model_types` (LeRobot's `register_subclass` idea, done by `__init_subclass__`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from pvi_pipeline.encoders.preprocessing import as_uint8_tensor
from pvi_pipeline.encoders.preprocessing import preprocess as preprocess_frames
from pvi_pipeline.encoders.spec import EncoderSpec, Preprocessing, short_side_for_crop
from pvi_pipeline.errors import UserError

# model_type (config.json) -> encoder class; filled by FrozenEncoder.__init_subclass__.
ENCODER_CLASSES: dict[str, type[FrozenEncoder]] = {}


class FrozenEncoder(nn.Module):
    """A frozen feature extractor: eval mode always, no grad, one forward over B·V per call.

    Subclasses set `name` (the cache feature name), `model_types` (config.json model_type values
    they load) and `frames` ("window" or "last"), and implement `make_spec`, `load_model` and
    `_encode`.
    """

    name: ClassVar[str]
    model_types: ClassVar[tuple[str, ...]]
    frames: ClassVar[str]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for attr in ("name", "model_types", "frames"):
            if not hasattr(cls, attr):
                raise TypeError(f"{cls.__name__} must define class attribute {attr!r}")
        for model_type in cls.model_types:
            ENCODER_CLASSES[model_type] = cls

    def __init__(self, model: nn.Module, spec: EncoderSpec):
        super().__init__()
        self.model = model.eval().requires_grad_(False)
        self.spec = spec

    # ---- what a subclass provides ----

    @classmethod
    def make_spec(cls, config: dict[str, Any], **fields: Any) -> EncoderSpec:
        """Spec from a config dict alone (no weights)."""
        raise NotImplementedError

    @classmethod
    def _spec(cls, config: dict[str, Any], crop: int, tubelet_size: int, **fields: Any) -> EncoderSpec:
        """The spec of a ViT-style encoder: patch tokens of `crop` px frames, V-JEPA2's resize rule."""
        return EncoderSpec(
            name=cls.name,
            model_type=config["model_type"],
            preprocessing=Preprocessing(short_side=short_side_for_crop(crop), crop=crop),
            frames=cls.frames,
            width=int(config["hidden_size"]),
            patch_size=int(config["patch_size"]),
            tubelet_size=tubelet_size,
            config=config,
            **fields,
        )

    @classmethod
    def load_model(cls, folder: Path, dtype: torch.dtype) -> nn.Module:
        """The module that runs, loaded with `from_pretrained(folder)`."""
        raise NotImplementedError

    @classmethod
    def build_meta_model(cls, config: dict[str, Any]) -> nn.Module:
        """The same module on the meta device (for parameter counts without weights)."""
        raise NotImplementedError

    @classmethod
    def check_options(cls, pool: int, last_tubelet_only: bool) -> None:
        if pool < 1:
            raise UserError(f"encoder option pool: must be >= 1, got {pool}")
        if last_tubelet_only:
            raise UserError(f"encoder option last_tubelet_only: only V-JEPA2 has tubelets, not {cls.name}")

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        """Preprocessed float [B, V, T, 3, crop, crop] on the model's device -> [B, V·N, d_E]."""
        raise NotImplementedError

    # ---- the contract other layers use ----

    @property
    def width(self) -> int:
        return self.spec.width

    @property
    def out_dtype(self) -> torch.dtype:
        return getattr(torch, self.spec.out_dtype)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def input_dtype(self) -> torch.dtype:
        """The dtype the forward casts its float input to (the weights')."""
        return next(self.model.parameters()).dtype

    def tokens(self, num_frames: int, num_views: int) -> int:
        """N_total per sample for a window of `num_frames` frames from `num_views` views."""
        return self.spec.tokens(num_frames, num_views)

    def train(self, mode: bool = True) -> FrozenEncoder:
        # Frozen: dropout/drop-path stay off whatever a parent module asks.
        return super().train(False)

    @torch.no_grad()
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames [B, V, T, H, W, 3] -> tokens [B, N_total, d_E] (out_dtype, model device)."""
        frames = as_uint8_tensor(frames, 6, "[B, V, T, H, W, 3]", f"{self.name} frames")
        if self.spec.frames == "last":
            frames = frames[:, :, -1:]  # an image encoder sees the current frame only
        b, v, t, h, w, _ = frames.shape
        x = self.preprocess(frames.reshape(b * v * t, h, w, 3))
        return self.encode_preprocessed(x.reshape(b, v, t, *x.shape[1:]))

    @torch.no_grad()
    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """uint8 frames [N, H, W, 3] -> float [N, 3, crop, crop] on the model's device.

        Per frame, so extract can preprocess each frame of an episode once and gather windows
        of preprocessed frames (a frame is in up to T windows) with the same result as `encode`.
        """
        return preprocess_frames(frames.to(self.device, non_blocking=True), self.spec.preprocessing)

    @torch.no_grad()
    def encode_preprocessed(self, x: torch.Tensor) -> torch.Tensor:
        """float [B, V, T, 3, crop, crop] from `preprocess` -> tokens [B, N_total, d_E]."""
        b, v, t = x.shape[:3]
        out = self._forward(x)
        expected = (b, self.tokens(t, v), self.width)
        if tuple(out.shape) != expected:
            raise RuntimeError(f"{self.name}: output {tuple(out.shape)} does not match its spec {expected}")
        return out
