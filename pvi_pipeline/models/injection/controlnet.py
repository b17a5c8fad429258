"""`controlnet`: ControlNet-style trainable DiT copy (paper §4.1 (2)).

* aux_projector: Linear(d_E -> 1536) per encoder (default init); tokens concatenated, then average-
  pooled along the sequence to the DiT's M tokens (the aux sequence is longer than the 49 state-action
  tokens, so it is resampled rather than added token by token).
* aux_condition: zero-init Linear(1536 -> 1536), the "zero convolution" on the condition (diffusers
  ControlNetConditioningEmbedding.conv_out); its output is added to h_0 entering the branch.
* branch: copy of the main DiT, keeping the VL cross-attention; injectors: 16 zero-init
  Linear(1536 -> 1536) added after each main block, as in PVI.

Frozen as in PVI: main DiT, vlln, vl_self_attention, the copy's unused output head. The
parameter counts match the paper's table (branch 0.586 | 0.593 B). aux_condition's gradient is zero
at step 0 (behind the zero injectors) and non-zero from step 1 on.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch.nn.functional as F
from torch import Tensor, nn

from pvi_pipeline.models.action_head import HeadContext
from pvi_pipeline.models.injection.base import InjectionMethod, zero_module


class ControlNetInjection(InjectionMethod):
    name = "controlnet"

    def build(self) -> None:
        D = self.cfg.inner_dim
        self.aux_projector = self.make_aux_projector(D, zero_when_zero_init=False)
        self.aux_condition = zero_module(nn.Linear(D, D)) if self.zero_init else nn.Linear(D, D)
        self.branch = self.make_branch()
        self.injectors = self.make_injectors()

    def copy_from_base(self) -> None:
        self.copy_dit(self.branch)

    def frozen_modules(self) -> list[str]:
        return ["head.model", *self.FROZEN_VL_STACK, *self.UNUSED_BRANCH_HEAD, *super().frozen_modules()]

    def encode_aux(self, batch: Mapping[str, Any]) -> Tensor:
        tokens = self.aux_projector(self.batch_aux(batch))  # (B, L, D)
        pooled = F.adaptive_avg_pool1d(tokens.transpose(1, 2), self.cfg.sequence_length).transpose(
            1, 2
        )  # (B, M, D)
        return self.aux_condition(pooled)

    def velocity(self, ctx: HeadContext, aux: Tensor, x_t: Tensor, tau: Tensor) -> Tensor:
        h0 = self.head.sequence(ctx, x_t, tau)  # (B, M, D)
        temb = self.branch.timestep_encoder(tau)
        control_states = self.branch.run_blocks(h0 + aux, ctx.vl_tokens, temb, context_mask=ctx.vl_mask)
        residuals = [inject(h) for inject, h in zip(self.injectors, control_states, strict=True)]
        out = self.head.model(h0, ctx.vl_tokens, tau, context_mask=ctx.vl_mask, block_residuals=residuals)
        return self.head.decode(ctx, out)
