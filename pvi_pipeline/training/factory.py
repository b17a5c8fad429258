"""Building the policy a run trains: the action head for the cache's VLM, the base weights, the method.

`base` trains a `FlowMatchingActionHead` from scratch (the stand-in for a pretrained VLA); every
other method wraps a head holding the base weights (a base run's checkpoint or N1.5 action-head
safetensors) with `models.make_method`, which decides what trains.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import torch

from pvi_pipeline.errors import UserError


def head_config_to_dict(cfg) -> dict:
    return cfg.to_dict() if hasattr(cfg, "to_dict") else dataclasses.asdict(cfg)


def head_config_from_dict(d: dict):
    from pvi_pipeline.models.config import ActionHeadConfig

    return ActionHeadConfig.from_dict(d)


def make_head_config(
    preset: str, vlm_width: int, dropout: float | None, env_state_dim: int = 0, vl_positions: int = 0
) -> dict:
    """Resolved ActionHeadConfig (as a dict) for the given preset, the cache's VLM width,
    (low-dim mode) the width of its environment_state and (--vl-positions) its VLM token count."""
    from pvi_pipeline.models.config import ActionHeadConfig

    overrides = {"backbone_embedding_dim": vlm_width, "env_state_dim": env_state_dim}
    if vl_positions:
        overrides["vl_positions"] = vl_positions
    if dropout is not None:  # both dropouts of N1.5: the DiT's and the VL self-attention's
        overrides["dropout"] = dropout
        overrides["vl_dropout"] = dropout
    try:
        cfg = ActionHeadConfig.preset(preset, **overrides)
    except (TypeError, ValueError) as err:
        raise UserError(f"action-head preset {preset!r} does not take overrides {overrides}: {err}") from err
    return head_config_to_dict(cfg)


def make_head(head_cfg: dict, device: torch.device | str = "cpu") -> torch.nn.Module:
    from pvi_pipeline.models.action_head import FlowMatchingActionHead

    return FlowMatchingActionHead(head_config_from_dict(head_cfg)).to(device)


def make_policy(
    method: str,
    head: torch.nn.Module,
    aux_dims: dict[str, int],
    zero_init: bool,
    freeze_projector: bool,
    aux_grids: dict[str, list[int]] | None = None,
):
    """(policy, trainable named parameters). `base`: the head itself with every parameter trainable.

    aux_grids ({encoder: [V, T, H, W]}, from the run record): the position-aware aux projector
    (`--aux-positions`); None: the paper's plain projector.
    """
    if method == "base":
        head.requires_grad_(True)
        return head, list(head.named_parameters())
    from pvi_pipeline.models import make_method

    policy = make_method(
        method,
        head,
        aux_dims=aux_dims,
        zero_init=zero_init,
        freeze_projector=freeze_projector,
        aux_grids=aux_grids,
    )
    trainable = policy.trainable_named_parameters()
    trainable = list(trainable.items()) if isinstance(trainable, dict) else list(trainable)
    return policy, trainable


def record_aux_grids(record) -> dict[str, list[int]] | None:
    """The aux token grids a run's policy is built with: the record's, when it trained with
    --aux-positions (None otherwise)."""
    if not record.train.aux_positions:
        return None
    missing = sorted(set(record.aux) - set(record.aux_grids))
    if missing:
        raise UserError(
            f"run record ({record.train.out}) trained with --aux-positions but has no token grid "
            f"(aux_grids) for {missing}; the policy cannot be rebuilt"
        )
    return {a: list(record.aux_grids[a]) for a in record.aux}


def aux_token_grid(spec, num_frames: int, num_tokens: int, where: str = "") -> list[int]:
    """[views, time slots, patch rows, patch cols] of an encoder's `num_tokens` tokens per sample.

    `spec`: an EncoderSpec or its dict (as the cache stores it). Per view an encoder returns
    time slots x grid x grid tokens (`EncoderSpec.tokens_per_view`; row-major patches per slot,
    slots in time order), views stacked: so views = num_tokens / tokens_per_view.
    """
    from pvi_pipeline.encoders.spec import EncoderSpec

    prefix = f"{where}: " if where else ""
    if isinstance(spec, dict):
        try:
            spec = EncoderSpec.from_dict(spec)
        except (KeyError, TypeError, ValueError) as err:
            raise UserError(
                f"{prefix}encoder spec {spec.get('name', '?')!r} does not describe its token layout "
                f"({type(err).__name__}: {err}); --aux-positions needs the patch size, crop, tubelet "
                "size and frames of a real encoder (re-extract the cache with one)"
            ) from err
    per_view = spec.tokens_per_view(num_frames)
    side = spec.grid
    slots = per_view // (side * side) if side else 0
    views = num_tokens // per_view if per_view else 0
    grid = [views, slots, side, side]
    if min(grid) < 1 or views * slots * side * side != num_tokens or slots * side * side != per_view:
        raise UserError(
            f"{prefix}encoder {spec.name!r}: {num_tokens} cached tokens per sample do not split into "
            f"views x {slots} time slots x {side} x {side} patches ({per_view} tokens per view for "
            f"{num_frames} frames, from its spec); the cache does not match its encoder spec, so "
            "--aux-positions cannot tell where each token came from"
        )
    return grid


def weights_identity(tensors: dict[str, torch.Tensor]) -> str:
    """Content hash of a state dict: names, dtypes, shapes and bytes (first 16 hex digits)."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        h.update(name.encode())
        h.update(f"{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def load_state_strict(module: torch.nn.Module, tensors: dict[str, torch.Tensor], source: Path | str) -> None:
    """`load_state_dict(strict=True)` with a UserError naming the file and the key mismatch."""
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    bad_shape = [k for k in own if k in tensors and tuple(own[k].shape) != tuple(tensors[k].shape)]
    if missing or unexpected or bad_shape:
        parts = []
        if missing:
            parts.append(f"missing {missing[:4]} ({len(missing)})")
        if unexpected:
            parts.append(f"unexpected {unexpected[:4]} ({len(unexpected)})")
        if bad_shape:
            k = bad_shape[0]
            parts.append(f"shape of {k}: file {tuple(tensors[k].shape)}, model {tuple(own[k].shape)}")
        raise UserError(f"{source}: weights do not fit the action head: " + "; ".join(parts))
    module.load_state_dict(tensors, strict=True)


def load_groot_head(path: Path, head: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Fill `head` from an N1.5 action-head safetensors; returns the head's state dict as loaded."""
    from pvi_pipeline.models import load_groot_action_head

    try:
        loaded = load_groot_action_head(path, head.cfg)
    except (ValueError, KeyError, RuntimeError) as err:
        raise UserError(f"{path}: not an N1.5 action head matching {type(head).__name__}: {err}") from err
    load_state_strict(head, loaded.state_dict(), path)
    return {k: v.detach().clone() for k, v in head.state_dict().items()}
