"""EncoderSpec: what a frozen encoder is, computed from its config alone.

A spec names the model, the checkpoint identity, the preprocessing, which frames of a window the
encoder reads and how many tokens of which width it returns. It is what the cache fingerprint and
the extract dry-run read: `spec_from_preset` computes it from the config alone (identity ""),
`checkpoint_spec` adds the identity by hashing the weights files, without building the model.
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

# ImageNet statistics (V-JEPA2 and DINOv2 both normalize with them).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

DTYPE_BYTES = {"float32": 4, "bfloat16": 2, "float16": 2}


def short_side_for_crop(crop: int) -> int:
    """V-JEPA2's resize rule: short side = int(crop * 256 / 224), i.e. 438 for the 384 crop.

    Same rule as transformers' `VJEPA2VideoProcessor`; the ratio equals the paper's 438/384 up to
    the integer cut (64 -> 73, 256 -> 292, 384 -> 438).
    """
    return int(crop * 256 / 224)


@dataclass(frozen=True)
class Preprocessing:
    """uint8 frames -> float [0, 1] -> short side resized -> center crop -> (x - mean) / std."""

    short_side: int
    crop: int
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    interpolation: str = "bilinear"
    antialias: bool = True
    # "uint8": resize the uint8 frames (transformers/torchvision processors); "float": resize floats.
    resize_dtype: str = "uint8"
    # "short_side_center_crop" (aspect kept, then square crop) or "resize_square" (GR00T's
    # VideoResize: the whole frame squashed to crop x crop).
    mode: str = "short_side_center_crop"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mean"], d["std"] = list(self.mean), list(self.std)
        return d


class SpecDict:
    """JSON round trip shared by the encoder and VLM specs (dataclasses with a `preprocessing`)."""

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)  # type: ignore[call-overload]
        d["preprocessing"] = self.preprocessing.to_dict()  # type: ignore[attr-defined]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        d = dict(d)
        p = dict(d.pop("preprocessing"))
        p["mean"], p["std"] = tuple(p["mean"]), tuple(p["std"])
        return cls(preprocessing=Preprocessing(**p), **d)


@dataclass(frozen=True)
class EncoderSpec(SpecDict):
    """Everything about a frozen encoder that later stages need, without its weights.

    name:           feature name in the cache ("vjepa2", "dinov2", "vlm")
    model_type:     transformers model_type ("vjepa2", "dinov2", "dinov2_with_registers",
                    "pvi_eagle_vlm")
    preset:         preset name, or "" for a user folder
    checkpoint:     folder the weights were read from ("" when built from the config alone)
    identity:       sha256 over config + weights bytes + preprocessing + options;
                    "" when the weights are unknown (spec built from a config alone)
    frames:         "window" (all T frames) or "last" (the current frame only)
    width:          d_E, the token width
    out_dtype:      dtype name of the output tensor ("float32", "bfloat16")
    patch_size, tubelet_size: token geometry; tubelet_size is 1 for image encoders
    pool:           spatial average pooling factor of the patch grid (1 = none)
    last_tubelet_only: V-JEPA2 only; keep the tokens of the last tubelet (the newest 2 frames)
    num_params:     parameters of the encoder module (predictor/heads that never run excluded)
    config:         the model config dict (what the identity hashes)
    """

    name: str
    model_type: str
    preset: str
    checkpoint: str
    identity: str
    preprocessing: Preprocessing
    frames: Literal["window", "last"]
    width: int
    out_dtype: str
    patch_size: int
    tubelet_size: int = 1
    pool: int = 1
    last_tubelet_only: bool = False
    num_params: int = 0
    config: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def grid(self) -> int:
        """Patch-grid side after pooling: (crop // patch) // pool."""
        return (self.preprocessing.crop // self.patch_size) // self.pool

    def tokens_per_view(self, num_frames: int) -> int:
        """Tokens one view contributes for a window of `num_frames` frames."""
        if self.frames == "last":
            return self.grid * self.grid
        # transformers repeats a clip shorter than one tubelet up to one tubelet.
        slots = max(num_frames, self.tubelet_size) // self.tubelet_size
        if self.last_tubelet_only:
            slots = 1
        return slots * self.grid * self.grid

    def tokens(self, num_frames: int, num_views: int) -> int:
        """N_total per sample: num_views * tokens_per_view(num_frames)."""
        return num_views * self.tokens_per_view(num_frames)

    def bytes_per_sample(self, num_frames: int, num_views: int) -> int:
        return self.tokens(num_frames, num_views) * self.width * DTYPE_BYTES[self.out_dtype]


# ---- identity hashing -----------------------------------------------------------------------------

WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth")

# Config keys that do not change what the model computes (bookkeeping written by save_pretrained).
_VOLATILE_CONFIG_KEYS = {"transformers_version", "_name_or_path", "architectures", "dtype", "torch_dtype"}


def canonical_config(config: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in sorted(config.items()) if k not in _VOLATILE_CONFIG_KEYS}


@functools.lru_cache(maxsize=256)
def _file_sha256(path: str, size: int, mtime_ns: int) -> bytes:
    """sha256 of one file, memoized per (path, size, mtime): the extract coordinator and the
    worker in the same process hash a multi-GB checkpoint once, and a rewritten file is hashed again."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").digest()


def weights_digest(folder: str | Path) -> str:
    """sha256 over the bytes of every weights file in `folder` (recursively, sorted by path)."""
    folder = Path(folder)
    h = hashlib.sha256()
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix in WEIGHT_SUFFIXES)
    for path in files:
        h.update(str(path.relative_to(folder)).encode())
        st = path.stat()
        h.update(_file_sha256(str(path.resolve()), st.st_size, st.st_mtime_ns))
    return h.hexdigest()


def identity_hash(
    model_type: str, config: dict[str, Any], weights_sha256: str, preprocessing: Preprocessing, **options: Any
) -> str:
    """Identity of an encoder: what it computes, not where it lives on disk."""
    payload = {
        "model_type": model_type,
        "config": canonical_config(config),
        "weights_sha256": weights_sha256,
        "preprocessing": preprocessing.to_dict(),
        "options": options,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()
