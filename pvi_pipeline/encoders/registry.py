"""Lookup: preset name or local HF folder -> loaded frozen encoder, or its spec without the model."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

# Importing the encoder modules registers their classes in ENCODER_CLASSES.
from pvi_pipeline.encoders import dinov2, vjepa2  # noqa: F401
from pvi_pipeline.encoders.base import ENCODER_CLASSES, FrozenEncoder
from pvi_pipeline.encoders.names import did_you_mean
from pvi_pipeline.encoders.presets import (
    PRESETS,
    VLM_PRESET_NAMES,
    checkpoint_dir,
    list_presets,
    quiet_transformers,
    read_config,
    tiny_preset_dir,
)
from pvi_pipeline.encoders.spec import EncoderSpec, identity_hash, weights_digest
from pvi_pipeline.errors import UserError

# Config fields a real checkpoint must agree on with the preset it is loaded as.
_GEOMETRY_KEYS = ("model_type", "hidden_size", "num_hidden_layers", "patch_size", "crop_size", "tubelet_size")


def _encoder_class(model_type: str, where: str) -> type[FrozenEncoder]:
    try:
        return ENCODER_CLASSES[model_type]
    except KeyError:
        raise UserError(
            f"{where}: model_type {model_type!r} is not a supported encoder "
            f"(supported: {sorted(ENCODER_CLASSES)})"
        ) from None


def _unknown_name(name: str, flag: str = "encoder") -> UserError:
    encoders = sorted(PRESETS)
    return UserError(
        f"{flag} {name!r}: not a preset and not a local folder (encoder presets: "
        f"{', '.join(encoders)}){did_you_mean(name, [*encoders, *VLM_PRESET_NAMES])}"
    )


def check_encoder_name(name: str, flag: str = "--encoder") -> str:
    """`name` if it is an encoder preset or a local encoder folder; else a UserError naming the
    flag, with the closest preset (a VLM given here is pointed to --vlm)."""
    if name in VLM_PRESET_NAMES or _is_vlm_folder(name):
        raise UserError(f"{flag} {name!r} is a VLM, not an image/video encoder; pass it as --vlm {name}")
    if name in PRESETS or Path(name).is_dir():
        return name
    raise _unknown_name(name, flag)


def check_vlm_name(name: str, flag: str = "--vlm") -> str:
    """`name` if it is a VLM preset or a local VLM folder; else a UserError that says VLM, names
    the flag and suggests the closest VLM preset (an encoder given here is pointed to --encoder)."""
    if name in VLM_PRESET_NAMES or _is_vlm_folder(name):
        return name
    if name in PRESETS:
        raise UserError(f"{flag} {name!r} is an image/video encoder, not a VLM; pass it as --encoder {name}")
    what = "a local folder without a VLM config.json" if Path(name).is_dir() else "not a VLM preset"
    raise UserError(
        f"{flag} {name!r}: {what} (VLM presets: {', '.join(VLM_PRESET_NAMES)}; 'none' stores no "
        f"VLM embeddings){did_you_mean(name, VLM_PRESET_NAMES)}"
    )


def default_dtype(device: torch.device, tiny: bool) -> torch.dtype:
    """float32 for tiny presets and on CPU; bfloat16 for real checkpoints on CUDA."""
    return torch.bfloat16 if device.type == "cuda" and not tiny else torch.float32


def resolve_folder(
    name: str, checkpoint: str | Path | None = None, home: str | Path | None = None
) -> tuple[Path, str]:
    """(folder holding config.json + weights, preset name or "") for a preset or a local folder."""
    if name in PRESETS:
        preset = PRESETS[name]
        folder = tiny_preset_dir(name, home) if preset.tiny else checkpoint_dir(preset, checkpoint)
        return folder, name
    if Path(name).is_dir():
        return Path(name), ""
    raise _unknown_name(name)


def _check_matches_preset(config: dict[str, Any], preset_name: str, folder: Path) -> None:
    known = PRESETS[preset_name].config
    for key in _GEOMETRY_KEYS:
        if key in known and key in config and config[key] != known[key]:
            raise UserError(
                f"{folder / 'config.json'}: field {key!r} is {config[key]!r} but preset {preset_name!r} "
                f"expects {known[key]!r}; pass the folder itself as the encoder name to use it as is"
            )


def _resolve(
    name: str, checkpoint: str | Path | None, pool: int, last_tubelet_only: bool, home: str | Path | None
) -> tuple[type[FrozenEncoder], Path, str, dict[str, Any]]:
    """(encoder class, folder, preset name or "", config.json) of a preset or local folder, checked."""
    if name in VLM_PRESET_NAMES:
        raise UserError(f"encoder {name!r} is a VLM preset; load it with load_vlm({name!r})")
    folder, preset_name = resolve_folder(name, checkpoint, home)
    config = read_config(folder)
    cls = _encoder_class(config["model_type"], str(folder / "config.json"))
    cls.check_options(pool, last_tubelet_only)
    if preset_name:
        _check_matches_preset(config, preset_name, folder)
    return cls, folder, preset_name, config


def _folder_spec(
    cls: type[FrozenEncoder],
    folder: Path,
    preset_name: str,
    config: dict[str, Any],
    *,
    out_dtype: str,
    pool: int,
    last_tubelet_only: bool,
    num_params: int,
) -> EncoderSpec:
    """The full spec of the encoder in `folder`, identity included.

    The one place the identity is computed: `load_encoder` and `checkpoint_spec` both call it,
    so a spec read without building the model always equals the loaded encoder's.
    """
    fields = dict(
        preset=preset_name,
        checkpoint=str(folder.resolve()),
        out_dtype=out_dtype,
        pool=pool,
        last_tubelet_only=last_tubelet_only,
        num_params=num_params,
    )
    probe = cls.make_spec(config, identity="", **fields)
    identity = identity_hash(
        probe.model_type,
        config,
        weights_digest(folder),
        probe.preprocessing,
        pool=pool,
        last_tubelet_only=last_tubelet_only,
        encoder=cls.name,
    )
    return cls.make_spec(config, identity=identity, **fields)


def load_encoder(
    name: str,
    *,
    checkpoint: str | Path | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    pool: int = 1,
    last_tubelet_only: bool = False,
    home: str | Path | None = None,
) -> FrozenEncoder:
    """A frozen encoder in eval mode on `device`.

    name:       a preset (`list_presets()`) or a local HF folder (model type read from config.json)
    checkpoint: local folder with the weights of a real preset (else $PVI_CHECKPOINT_DIR/<name>)
    dtype:      default float32, bfloat16 for real checkpoints on CUDA
    pool:       average-pool the patch grid pool x pool (fewer tokens to cache)
    last_tubelet_only: V-JEPA2: keep only the newest tubelet's tokens
    home:       pvi_pipeline cache root for tiny presets (default $PVI_HOME or ~/.cache/pvi_pipeline)
    """
    cls, folder, preset_name, config = _resolve(name, checkpoint, pool, last_tubelet_only, home)
    device = torch.device(device)
    tiny = bool(preset_name) and PRESETS[preset_name].tiny
    dtype = dtype or default_dtype(device, tiny)
    with quiet_transformers():
        model = cls.load_model(folder, dtype).to(device)
    spec = _folder_spec(
        cls,
        folder,
        preset_name,
        config,
        out_dtype=str(dtype).removeprefix("torch."),
        pool=pool,
        last_tubelet_only=last_tubelet_only,
        num_params=sum(p.numel() for p in model.parameters()),
    )
    return cls(model, spec)


def checkpoint_spec(
    name: str,
    *,
    checkpoint: str | Path | None = None,
    dtype: str | None = None,
    pool: int = 1,
    last_tubelet_only: bool = False,
    home: str | Path | None = None,
) -> Any:
    """The full spec of a preset or local folder, identity included, without building the model.

    Finds the weights as `load_encoder` / `load_vlm` do (a tiny preset is written to disk first,
    a paper preset needs `checkpoint=` or $PVI_CHECKPOINT_DIR, else a UserError says where to put
    it), reads the configs and hashes the weights files. Equals `load_encoder(...).spec` for the
    same arguments (dtype given as its name; default as `spec_from_preset`). VLM presets and VLM
    folders return a `VLMSpec` equal to `load_vlm(...).spec`.
    """
    if name in VLM_PRESET_NAMES or _is_vlm_folder(name):
        from pvi_pipeline.encoders.vlm import vlm_checkpoint_spec

        return vlm_checkpoint_spec(name, checkpoint=checkpoint, dtype=dtype, home=home)
    cls, folder, preset_name, config = _resolve(name, checkpoint, pool, last_tubelet_only, home)
    tiny = bool(preset_name) and PRESETS[preset_name].tiny
    meta = cls.build_meta_model(config)
    return _folder_spec(
        cls,
        folder,
        preset_name,
        config,
        out_dtype=dtype or ("float32" if tiny else "bfloat16"),
        pool=pool,
        last_tubelet_only=last_tubelet_only,
        num_params=sum(p.numel() for p in meta.parameters()),
    )


def _is_vlm_folder(name: str) -> bool:
    from pvi_pipeline.encoders.vlm import MODEL_TYPE

    if not (Path(name) / "config.json").is_file():
        return False
    return read_config(Path(name))["model_type"] == MODEL_TYPE


def spec_from_preset(
    name: str,
    *,
    dtype: str | None = None,
    pool: int = 1,
    last_tubelet_only: bool = False,
) -> Any:
    """The spec of a preset or local folder from its config alone: no weights are read.

    Parameter counts come from the model built on the meta device. `identity` is "" (the weights
    are unknown; `checkpoint_spec` gives the spec with the identity). dtype: output dtype name; default "float32" for tiny presets, "bfloat16" for
    the paper presets (their GPU setting). VLM presets return a `VLMSpec`.
    """
    if name in VLM_PRESET_NAMES:
        from pvi_pipeline.encoders.vlm import vlm_spec_from_preset

        return vlm_spec_from_preset(name, dtype=dtype)
    if name in PRESETS:
        preset = PRESETS[name]
        config, tiny, where = dict(preset.config), preset.tiny, f"preset {name!r}"
    elif Path(name).is_dir():
        config, tiny, where = read_config(Path(name)), False, str(Path(name) / "config.json")
        if config["model_type"] == "pvi_eagle_vlm":
            from pvi_pipeline.encoders.vlm import vlm_spec_from_preset

            return vlm_spec_from_preset(name, dtype=dtype)
    else:
        raise _unknown_name(name)
    cls = _encoder_class(config["model_type"], where)
    cls.check_options(pool, last_tubelet_only)
    meta = cls.build_meta_model(config)
    return cls.make_spec(
        config,
        preset=name if name in PRESETS else "",
        checkpoint="",
        identity="",
        out_dtype=dtype or ("float32" if tiny else "bfloat16"),
        pool=pool,
        last_tubelet_only=last_tubelet_only,
        num_params=sum(p.numel() for p in meta.parameters()),
    )


__all__ = [
    "EncoderSpec",
    "check_encoder_name",
    "check_vlm_name",
    "checkpoint_spec",
    "list_presets",
    "load_encoder",
    "resolve_folder",
    "spec_from_preset",
]
