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


def make_head_config(preset: str, vlm_width: int, dropout: float | None, env_state_dim: int = 0) -> dict:
    """Resolved ActionHeadConfig (as a dict) for the given preset, the cache's VLM width and
    (low-dim mode) the width of its environment_state."""
    from pvi_pipeline.models.config import ActionHeadConfig

    overrides = {"backbone_embedding_dim": vlm_width, "env_state_dim": env_state_dim}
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
    method: str, head: torch.nn.Module, aux_dims: dict[str, int], zero_init: bool, freeze_projector: bool
):
    """(policy, trainable named parameters). `base`: the head itself with every parameter trainable."""
    if method == "base":
        head.requires_grad_(True)
        return head, list(head.named_parameters())
    from pvi_pipeline.models import make_method

    policy = make_method(
        method, head, aux_dims=aux_dims, zero_init=zero_init, freeze_projector=freeze_projector
    )
    trainable = policy.trainable_named_parameters()
    trainable = list(trainable.items()) if isinstance(trainable, dict) else list(trainable)
    return policy, trainable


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
