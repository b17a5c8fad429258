"""Encoder presets: tiny CPU models written to disk once, and the paper's real checkpoints.

Tiny presets are the real transformers classes with small configs and a fixed seed. They are
saved with `save_pretrained` into `$PVI_HOME/presets/<name>/<recipe hash>` (default
`~/.cache/pvi_pipeline/presets/...`), built in a temporary folder and renamed into place, so two
processes racing to create one leave one complete folder. They are then loaded by the same
`from_pretrained(dir)` code as real checkpoints.

Real presets hold their configs here as plain dicts, so token counts, widths and parameter counts
come from configs without any weights; their weights are read from a local folder given as
`checkpoint=` or found under `$PVI_CHECKPOINT_DIR/<preset name or HF repo name>`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pvi_pipeline.errors import UserError

PVI_HOME_ENV = "PVI_HOME"
CHECKPOINT_DIR_ENV = "PVI_CHECKPOINT_DIR"


@dataclass(frozen=True)
class Preset:
    """A named encoder: `config` is the HF config dict (model_type included).

    tiny presets are built from `config` with `seed`; checkpoint presets name the HF repo their
    weights come from (`hf_repo`) for the error message that says where to put them.
    """

    name: str
    config: dict[str, Any]
    tiny: bool
    seed: int = 0
    hf_repo: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def model_type(self) -> str:
        return self.config["model_type"]

    @property
    def recipe_hash(self) -> str:
        payload = {"config": self.config, "seed": self.seed, "extra": self.extra}
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


# ---- configs ------------------------------------------------------------------------------------

# facebook/vjepa2-vitg-fpc64-384: ViT-g/16, 1408 wide, 40 layers, 22 heads, MLP 6144 (48/11 ratio),
# tubelet 2, crop 384. The predictor entries only matter for loading the checkpoint's config.
VJEPA2_VITG_384 = {
    "model_type": "vjepa2",
    "patch_size": 16,
    "crop_size": 384,
    "frames_per_clip": 64,
    "tubelet_size": 2,
    "hidden_size": 1408,
    "in_chans": 3,
    "num_attention_heads": 22,
    "num_hidden_layers": 40,
    "mlp_ratio": 48 / 11,
    "layer_norm_eps": 1e-6,
    "qkv_bias": True,
    "hidden_act": "gelu",
    "drop_path_rate": 0.0,
    "pred_hidden_size": 384,
    "pred_num_attention_heads": 12,
    "pred_num_hidden_layers": 12,
    "pred_num_mask_tokens": 10,
}

# facebook/dinov2-giant: ViT-g/14, 1536 wide, 40 layers, 24 heads, SwiGLU FFN (mlp_ratio 4 ->
# 4096 hidden after the 2/3 rule), layerscale 1.0, position embeddings for 518 px.
DINOV2_GIANT = {
    "model_type": "dinov2",
    "hidden_size": 1536,
    "num_hidden_layers": 40,
    "num_attention_heads": 24,
    "mlp_ratio": 4,
    "use_swiglu_ffn": True,
    "image_size": 518,
    "patch_size": 14,
    "layerscale_value": 1.0,
    "layer_norm_eps": 1e-6,
    "qkv_bias": True,
    "hidden_act": "gelu",
    "drop_path_rate": 0.0,
}

# Tiny: same classes, 64 px crops (4 x 4 patch grids), 2 layers, width 64.
VJEPA2_TINY = {
    **VJEPA2_VITG_384,
    "crop_size": 64,
    "frames_per_clip": 16,
    "hidden_size": 64,
    "num_attention_heads": 4,
    "num_hidden_layers": 2,
    "mlp_ratio": 4.0,
    "pred_hidden_size": 32,
    "pred_num_attention_heads": 2,
    "pred_num_hidden_layers": 1,
}

# image_size 98 (7 x 7 position grid) differs from the 64 px crop (4 x 4) on purpose: it runs the
# same position-embedding interpolation as dinov2-giant at 384 px.
DINOV2_TINY = {
    **DINOV2_GIANT,
    "hidden_size": 64,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "image_size": 98,
    "pvi_crop_size": 64,
}

DINOV2_REG_TINY = {**DINOV2_TINY, "model_type": "dinov2_with_registers", "num_register_tokens": 4}

PRESETS: dict[str, Preset] = {
    p.name: p
    for p in [
        Preset("vjepa2-tiny", VJEPA2_TINY, tiny=True, seed=0),
        Preset("dinov2-tiny", DINOV2_TINY, tiny=True, seed=0),
        Preset("dinov2-reg-tiny", DINOV2_REG_TINY, tiny=True, seed=0),
        Preset("vjepa2-vitg-384", VJEPA2_VITG_384, tiny=False, hf_repo="facebook/vjepa2-vitg-fpc64-384"),
        Preset("dinov2-giant", DINOV2_GIANT, tiny=False, hf_repo="facebook/dinov2-giant"),
    ]
}

# VLM presets live in vlm.py (a composite folder, not one HF model); registered here by name.
VLM_PRESET_NAMES = ("vlm-tiny", "vlm-groot-n1.5")


def list_presets() -> list[str]:
    """Every preset name accepted by `load_encoder` / `load_vlm` / `spec_from_preset`."""
    return sorted([*PRESETS, *VLM_PRESET_NAMES])


# ---- folders ------------------------------------------------------------------------------------


def pvi_home(home: str | Path | None = None) -> Path:
    """Root of pvi_pipeline's own cache: `home`, else $PVI_HOME, else ~/.cache/pvi_pipeline."""
    if home is not None:
        return Path(home)
    return Path(os.environ.get(PVI_HOME_ENV) or Path.home() / ".cache" / "pvi_pipeline")


@contextlib.contextmanager
def quiet_transformers() -> Iterator[None]:
    """Hide transformers' per-call progress bars while saving/loading small folders."""
    from transformers.utils import logging as hf_logging

    was_enabled = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if was_enabled:
            hf_logging.enable_progress_bar()


def materialize(
    name: str, recipe_hash: str, write: Callable[[Path], None], home: str | Path | None = None
) -> Path:
    """Folder `<home>/presets/<name>/<recipe_hash>`, created once by `write(tmp_dir)`.

    Built in a temporary sibling folder and renamed into place: a reader never sees a partial
    folder, and when two processes race the loser's copy is discarded (os.rename onto an
    existing non-empty folder fails).
    """
    final = pvi_home(home) / "presets" / name / recipe_hash
    if final.is_dir():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    # mkdir, not tempfile.mkdtemp: its 0700 folder would keep the preset from the team sharing
    # PVI_HOME; mkdir applies the user's umask like every other folder we create.
    tmp = final.parent / f".{recipe_hash}.tmp-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    try:
        write(tmp)
        _share_like_umask(tmp)
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def _umask() -> int:
    """This process's umask, read without changing it where /proc says it (Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _share_like_umask(folder: Path) -> None:
    """Give the files under `folder` the modes a plain open() would: safetensors writes its files
    0600, which would keep the preset from the team sharing PVI_HOME."""
    mask = _umask()
    for dirpath, dirs, files in os.walk(folder):
        for name in files:
            os.chmod(os.path.join(dirpath, name), 0o666 & ~mask)
        for name in dirs:
            os.chmod(os.path.join(dirpath, name), 0o777 & ~mask)


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Fixed torch seed inside, the caller's RNG state restored after."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def write_tiny_encoder(preset: Preset, folder: Path) -> None:
    """Build the preset's model with its seed and `save_pretrained` it into `folder`."""
    from transformers import AutoConfig, AutoModel

    config = AutoConfig.for_model(**preset.config)
    with seeded(preset.seed), quiet_transformers():
        model = AutoModel.from_config(config)
        model.save_pretrained(folder)


def tiny_preset_dir(name: str, home: str | Path | None = None) -> Path:
    preset = PRESETS[name]
    return materialize(name, preset.recipe_hash, lambda d: write_tiny_encoder(preset, d), home)


def checkpoint_dir(preset: Preset, checkpoint: str | Path | None) -> Path:
    """Local folder holding a real preset's weights, or a UserError saying where to put them."""
    repo_name = preset.hf_repo.split("/")[-1]
    if checkpoint is not None:
        candidates = [Path(checkpoint)]
    elif os.environ.get(CHECKPOINT_DIR_ENV):
        root = Path(os.environ[CHECKPOINT_DIR_ENV])
        candidates = [root / preset.name, root / repo_name]
    else:
        candidates = []
    for path in candidates:
        if (path / "config.json").is_file():
            return path
    looked = ", ".join(str(p) for p in candidates) or "nowhere (no checkpoint given)"
    raise UserError(
        f"encoder {preset.name!r}: no checkpoint folder with a config.json found (looked in: {looked}). "
        f"Download {preset.hf_repo} (e.g. `hf download {preset.hf_repo} --local-dir DIR`) and pass "
        f"checkpoint=DIR, or set {CHECKPOINT_DIR_ENV} so that ${CHECKPOINT_DIR_ENV}/{preset.name} or "
        f"${CHECKPOINT_DIR_ENV}/{repo_name} is that folder."
    )


def read_config(folder: Path) -> dict[str, Any]:
    path = folder / "config.json"
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: not found; an encoder folder needs an HF config.json") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if "model_type" not in config:
        raise UserError(f"{path}: field 'model_type' is missing")
    return config
