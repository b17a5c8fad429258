"""`controlvla`: ControlVLA-style decoupled cross-attention (paper §4.1 (4)).

aux_projector: Linear(d_E -> 2048) per encoder (default init). In every main cross-attention block
an added term softmax(Q K_z^T / sqrt(d)) V_z joins the standard attention before the output
projection, with K_z = to_k(z), V_z = to_v(z) zero-init Linear(2048 -> 1536) per block
(`aux_kv.<i>`). The whole action head and the new layers train.

Zero init: V_z = 0 makes the term exactly 0 at step 0. V_z gets a gradient at step 0; K_z's
gradient is zero then (all values are zero, so the logits do not matter) and non-zero from step 1.
Parameter count: projector + 8 x (K_z, V_z) = 0.053 B; the paper's table says 0.062 B, a gap of
~8.4 M that its text does not explain (see docs in models/params.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from pvi_pipeline.models.action_head import HeadContext
from pvi_pipeline.models.injection.base import InjectionMethod, zero_module


class AuxKV(nn.Module):
    def __init__(self, context_dim: int, inner_dim: int, zero: bool):
        super().__init__()
        self.to_k = nn.Linear(context_dim, inner_dim)
        self.to_v = nn.Linear(context_dim, inner_dim)
        if zero:
            zero_module(self)

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        return self.to_k(z), self.to_v(z)  # (B, L, inner) each


class ControlVLAInjection(InjectionMethod):
    name = "controlvla"

    def build(self) -> None:
        Dvl = self.cfg.backbone_embedding_dim
        self.aux_projector = self.make_aux_projector(Dvl, zero_when_zero_init=False)
        cross = self.head.model.cross_block_indices
        self.aux_kv = nn.ModuleDict({str(i): AuxKV(Dvl, self.cfg.inner_dim, self.zero_init) for i in cross})

    def encode_aux(self, batch: Mapping[str, Any]) -> list[tuple[Tensor, Tensor] | None]:
        z = self.aux_projector(self.batch_aux(batch))  # (B, L, 2048)
        kv: list[tuple[Tensor, Tensor] | None] = [None] * self.cfg.num_layers
        for key, module in self.aux_kv.items():
            kv[int(key)] = module(z)
        return kv

    def velocity(self, ctx: HeadContext, aux: list, x_t: Tensor, tau: Tensor) -> Tensor:
        return self.head.velocity(ctx, x_t, tau, aux_kv=aux)
