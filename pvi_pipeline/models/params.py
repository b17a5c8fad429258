"""Parameter breakdown in the paper's layout (supplementary Tables: VLM, Main DiT, Others, Aux
encoder, Plug-in branch; trainable | total), computed from a policy's real modules.

    bd = param_breakdown("groot-n1.5", method="pvi", aux_dims={"vjepa2": 1408},
                         vlm_params=1_655_357_376, aux_params={"vjepa2": 1_012_173_952})
    bd["rows"]["Plug-in branch"]  # {"trainable": 584750080, "total": 591045632}

Rows: `head.model.*` -> Main DiT; other `head.*` -> Others; everything else in the policy -> Plug-in
branch. The VLM and the aux encoders are not part of the policy (frozen, outside models/): their
counts are passed in (`pvi_pipeline.stages.params` computes them from transformers configs on the
meta device). The baseline (`none`) uses no aux encoder, so its aux row is 0.

Position-aware injection (`aux_grids=` passed through to make_method; `train --aux-positions`):
its code `aux_projector.positions.*` counts in the Plug-in branch row, (V + T + H + W) x d_E per
encoder (77,440 for V-JEPA2 ViT-g/384 in the paper's 3-view 8-frame window). Off by default, so
the rows reproduce the paper's tables.

ControlVLA: this implementation's branch is projector + 8 x (K_z, V_z) = 53.2 M; the paper's table
reads 0.062 B. The remaining ~8.4 M is not explained by the paper's text (a 3-layer 2048-wide
projector would fit it exactly); we keep the single-Linear projector the text describes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from pvi_pipeline.models.action_head import FlowMatchingActionHead
from pvi_pipeline.models.config import ActionHeadConfig

ROWS = ("VLM", "Main DiT", "Others", "Aux encoder", "Plug-in branch")

# Supplementary Tables (billions, trainable | total; ratio in %), keyed (method, aux).
PAPER_TABLES: dict[tuple[str, str], dict[str, Any]] = {
    ("none", "vjepa2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.550, 0.550),
        "Others": (0.518, 0.518),
        "Aux encoder": (0.000, 0.000),
        "Plug-in branch": (0.000, 0.000),
        "Total model": (1.069, 2.724),
        "ratio": 39.23,
    },
    ("pvi", "vjepa2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.000, 0.550),
        "Others": (0.317, 0.518),
        "Aux encoder": (0.000, 1.012),
        "Plug-in branch": (0.585, 0.591),
        "Total model": (0.902, 4.327),
        "ratio": 20.84,
    },
    ("concat", "vjepa2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.550, 0.550),
        "Others": (0.518, 0.518),
        "Aux encoder": (0.000, 1.012),
        "Plug-in branch": (0.003, 0.003),
        "Total model": (1.072, 3.739),
        "ratio": 28.66,
    },
    ("controlvla", "vjepa2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.550, 0.550),
        "Others": (0.518, 0.518),
        "Aux encoder": (0.000, 1.012),
        "Plug-in branch": (0.062, 0.062),
        "Total model": (1.130, 3.798),
        "ratio": 29.76,
    },
    ("controlnet", "vjepa2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.000, 0.550),
        "Others": (0.317, 0.518),
        "Aux encoder": (0.000, 1.012),
        "Plug-in branch": (0.586, 0.593),
        "Total model": (0.903, 4.329),
        "ratio": 20.87,
    },
    ("referencenet", "vjepa2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.550, 0.550),
        "Others": (0.317, 0.518),
        "Aux encoder": (0.000, 1.012),
        "Plug-in branch": (0.571, 0.578),
        "Total model": (1.439, 4.314),
        "ratio": 33.35,
    },
    ("pvi", "dinov2"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.000, 0.550),
        "Others": (0.317, 0.518),
        "Aux encoder": (0.000, 1.136),
        "Plug-in branch": (0.585, 0.591),
        "Total model": (0.902, 4.452),
        "ratio": 20.26,
    },
    ("pvi", "both"): {
        "VLM": (0.000, 1.655),
        "Main DiT": (0.000, 0.550),
        "Others": (0.317, 0.518),
        "Aux encoder": (0.000, 2.149),
        "Plug-in branch": (0.588, 0.594),
        "Total model": (0.905, 5.467),
        "ratio": 16.55,
    },
}


def build_on_meta(
    cfg: ActionHeadConfig | str,
    method: str = "none",
    aux_dims: Mapping[str, int] | None = None,
    **method_kwargs: Any,
) -> nn.Module:
    """A policy with no storage (meta device): shapes and trainable flags only."""
    from pvi_pipeline.models.injection import make_method

    if isinstance(cfg, str):
        cfg = ActionHeadConfig.preset(cfg)
    with torch.device("meta"):
        head = FlowMatchingActionHead(cfg)
    return make_method(method, head, aux_dims, **method_kwargs)


def _row_of(name: str) -> str:
    if name.startswith("head.model."):
        return "Main DiT"
    if name.startswith("head."):
        return "Others"
    return "Plug-in branch"


def param_breakdown(
    policy_or_config: nn.Module | ActionHeadConfig | str,
    *,
    method: str = "none",
    aux_dims: Mapping[str, int] | None = None,
    vlm_params: int = 0,
    aux_params: Mapping[str, int] | int = 0,
    **method_kwargs: Any,
) -> dict[str, Any]:
    """Counts per row: {"rows": {row: {"trainable", "total"}}, "total": {...}, "trainable_ratio"}.

    `policy_or_config`: an injection-method policy, a bare FlowMatchingActionHead (counted as the
    baseline), or an ActionHeadConfig / preset name (then built on the meta device with `method`).
    """
    policy = policy_or_config
    if isinstance(policy, ActionHeadConfig | str):
        policy = build_on_meta(policy, method, aux_dims, **method_kwargs)
    if isinstance(policy, FlowMatchingActionHead):
        named = [("head." + n, p) for n, p in policy.named_parameters()]
        uses_aux = False
    else:
        named = list(policy.named_parameters())
        uses_aux = getattr(policy, "name", "none") != "none"
    rows = {row: {"trainable": 0, "total": 0} for row in ROWS}
    rows["VLM"]["total"] = int(vlm_params)
    if uses_aux:
        rows["Aux encoder"]["total"] = int(
            aux_params if isinstance(aux_params, int) else sum(aux_params.values())
        )
    for name, p in named:
        row = rows[_row_of(name)]
        row["total"] += p.numel()
        if p.requires_grad:
            row["trainable"] += p.numel()
    total = {k: sum(r[k] for r in rows.values()) for k in ("trainable", "total")}
    return {
        "rows": rows,
        "total": total,
        "trainable_ratio": total["trainable"] / total["total"] if total["total"] else 0.0,
    }


def breakdown_unit(columns: Mapping[str, Mapping[str, Any]]) -> tuple[str, float]:
    """("B", 1e9) as the paper prints, or ("M", 1e6) when some non-zero count would print as 0.000 B
    (the tiny preset's action head)."""
    counts = [
        r[k]
        for bd in columns.values()
        for r in (*bd["rows"].values(), bd["total"])
        for k in ("trainable", "total")
        if r[k]
    ]
    return ("M", 1e6) if counts and min(counts) < 5e5 else ("B", 1e9)


def format_breakdowns(columns: Mapping[str, Mapping[str, Any]]) -> str:
    """A text table, one `trainable | total` column per breakdown, side by side, in billions
    (or millions, see `breakdown_unit`; the unit is named in the header)."""
    names = list(columns)
    unit, scale = breakdown_unit(columns)
    width = max(15, *(len(n) for n in names))
    lines = ["Quantity".ljust(16) + "".join(n.center(width + 2) for n in names)]
    lines.append(f"({unit} params)".ljust(16) + "".join("train | total".center(width + 2) for _ in names))
    for row in (*ROWS, "Total model"):
        cells = []
        for bd in columns.values():
            r = bd["total"] if row == "Total model" else bd["rows"][row]
            cells.append(f"{r['trainable'] / scale:.3f} | {r['total'] / scale:.3f}".center(width + 2))
        lines.append(row.ljust(16) + "".join(cells))
    lines.append(
        "Trainable ratio".ljust(16)
        + "".join(f"{100 * bd['trainable_ratio']:.2f}%".center(width + 2) for bd in columns.values())
    )
    return "\n".join(lines)
