"""Loading GR00T N1.5 action-head weights by name, and identifying a base head.

    head = load_groot_action_head("/ckpt/GR00T-N1.5-3B")             # dir with config.json + safetensors
    head = load_groot_action_head(state_dict, ActionHeadConfig.preset("groot-n1.5"))

Keys are those of HF `save_pretrained` of GR00T_N1_5 (docs/reference/groot_n15_action_head.md §5.1): `action_head.` is stripped
(LeRobot ports add `_groot_model.` in front, also stripped); `backbone.*` keys are ignored. The load is
strict: a missing, unexpected or wrongly shaped key raises with the key names.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from pvi_pipeline.errors import UserError
from pvi_pipeline.models.action_head import FlowMatchingActionHead
from pvi_pipeline.models.config import ActionHeadConfig

PREFIXES = ("_groot_model.action_head.", "action_head.")


def action_head_state_dict(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The `action_head.*` entries of a GR00T checkpoint state_dict, prefix stripped."""
    out = {}
    for key, value in state_dict.items():
        for prefix in PREFIXES:
            if key.startswith(prefix):
                out[key[len(prefix) :]] = value
                break
    if not out:  # already stripped: a bare action-head state_dict
        out = {
            k: v for k, v in state_dict.items() if not k.startswith(("backbone.", "_groot_model.backbone."))
        }
    return out


def read_checkpoint(path: str | Path) -> tuple[dict[str, Tensor], dict | None]:
    """(state_dict, config.json dict or None) from a .safetensors/.pt file or an HF folder (sharded ok)."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: checkpoint not found")
    config = None
    if path.is_dir():
        if (path / "config.json").exists():
            config = json.loads((path / "config.json").read_text())
        index = path / "model.safetensors.index.json"
        if index.exists():
            files = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        else:
            files = sorted(p.name for p in path.glob("*.safetensors"))
        if not files:
            raise UserError(f"{path}: no *.safetensors files in the checkpoint folder")
        state: dict[str, Tensor] = {}
        for name in files:
            state.update(load_file(str(path / name)))
        return state, config
    if path.suffix == ".safetensors":
        return load_file(str(path)), config
    return torch.load(path, map_location="cpu", weights_only=True), config


def load_action_head_weights(
    head: nn.Module, state_dict: Mapping[str, Tensor], *, source: str = "state_dict"
) -> None:
    """Strict, shape-checked copy into `head` (assign when the head lives on the meta device)."""
    expected = head.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    wrong = [
        f"{k}: checkpoint {tuple(state_dict[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(state_dict))
        if tuple(state_dict[k].shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or wrong:
        raise UserError(
            f"{source}: action-head weights do not match the model "
            f"({len(missing)} missing, {len(unexpected)} unexpected, {len(wrong)} wrong shape). "
            f"missing: {missing[:8]}; unexpected: {unexpected[:8]}; wrong shape: {wrong[:8]}"
        )
    on_meta = any(p.is_meta for p in head.parameters())
    head.load_state_dict(dict(state_dict), strict=True, assign=on_meta)


def load_groot_action_head(
    path_or_state_dict: str | Path | Mapping[str, Tensor],
    cfg: ActionHeadConfig | None = None,
    *,
    device: torch.device | str = "cpu",
    **overrides,
) -> FlowMatchingActionHead:
    """Build a FlowMatchingActionHead and load N1.5 `action_head.*` weights into it (strict).

    The config comes from `cfg`, else from the checkpoint's config.json, else the `groot-n1.5`
    preset; `overrides` (e.g. state_dim=14) apply on top. device="meta" checks names and shapes only.
    """
    if isinstance(path_or_state_dict, Mapping):
        state, config, source = dict(path_or_state_dict), None, "state_dict"
    else:
        state, config = read_checkpoint(path_or_state_dict)
        source = str(path_or_state_dict)
    if cfg is None:
        cfg = (
            ActionHeadConfig.from_groot_config(config, **overrides)
            if config is not None
            else ActionHeadConfig.preset("groot-n1.5", **overrides)
        )
    with torch.device(device):
        head = FlowMatchingActionHead(cfg)
    load_action_head_weights(head, action_head_state_dict(state), source=source)
    return head


def base_identity(weights: nn.Module | Mapping[str, Tensor]) -> str:
    """sha256 over (name, dtype, shape, bytes) of every tensor, sorted by name: "sha256:<hex>".

    Meta tensors contribute name, dtype and shape only (no values exist).
    """
    tensors = weights.state_dict() if isinstance(weights, nn.Module) else weights
    digest = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name]
        digest.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        if not t.is_meta:
            digest.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + digest.hexdigest()
