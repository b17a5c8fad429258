"""Frozen feature extractors: V-JEPA2, DINOv2 and a GR00T N1.5-style VLM, behind one protocol.

from pvi_pipeline.encoders import load_encoder, load_vlm, list_presets, spec_from_preset
enc = load_encoder("vjepa2-tiny")                 # or "vjepa2-vitg-384", checkpoint="/dir"
tokens = enc.encode(frames)                       # uint8 [B, V, T, H, W, 3] -> [B, N, d_E]
vlm = load_vlm("vlm-tiny")
emb, mask = vlm.encode(images, instructions)      # [B, V, H, W, 3] -> [B, S, D], [B, S]
spec = spec_from_preset("vjepa2-vitg-384")        # sizes from the config alone, no weights
spec = checkpoint_spec("vjepa2-tiny")             # + identity (weights hashed), no model built
"""

from pvi_pipeline.encoders.base import ENCODER_CLASSES, FrozenEncoder
from pvi_pipeline.encoders.presets import list_presets
from pvi_pipeline.encoders.registry import (
    check_encoder_name,
    check_vlm_name,
    checkpoint_spec,
    load_encoder,
    spec_from_preset,
)
from pvi_pipeline.encoders.spec import EncoderSpec, Preprocessing
from pvi_pipeline.encoders.vlm import VLMEncoder, VLMSpec, load_vlm

__all__ = [
    "ENCODER_CLASSES",
    "EncoderSpec",
    "FrozenEncoder",
    "Preprocessing",
    "VLMEncoder",
    "VLMSpec",
    "check_encoder_name",
    "check_vlm_name",
    "checkpoint_spec",
    "list_presets",
    "load_encoder",
    "load_vlm",
    "spec_from_preset",
]
