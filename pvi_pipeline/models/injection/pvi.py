"""`pvi`: Plug-in Visual Injection (paper §3.3-3.5).

* aux_projector: Linear(d_E -> 2048) per encoder (zero-init), tokens concatenated on the sequence:
  z_aux~ [B, L, 2048].
* branch: a DiT copied from the main DiT (`from_base`); its cross-attention K/V read z_aux~ instead
  of the VL tokens. The same initial tokens h_0 (state, future, action tokens) feed both paths.
* injectors: 16 zero-init Linear(1536 -> 1536); after main block i,
  h_main_i = f_main_i(h_main_{i-1}, z_vl) + Z_i(h_copy_i).

Frozen: main DiT, vlln, vl_self_attention (VLM and aux encoders live outside). The copy's output head
(proj_out_1/2) is never used by a per-block injection, so it stays frozen. Trainable: projector,
copy branch (timestep encoder + blocks), injectors, state/action encoders, action decoder, position
embedding and future tokens (N1.5 never freezes them; the paper's 901.73 M trainable counts them).

Zero init and gradients: the paper zero-inits both W_proj and Z_i. Step 0 then reproduces the base
head exactly. Z_i gets a gradient at step 0 (its input h_copy_i is non-zero: the copy attends to
zero tokens and still computes); W_proj's only path to the loss runs through the zero Z_i, so its
gradient is exactly zero at step 0 and becomes non-zero once Z_i has moved (step 1 on). This is
the ControlNet "zero convolution" argument. `zero_init=False` uses default init for both;
`freeze_projector=True` freezes W_proj at its (seeded, non-zero) default init.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor

from pvi_pipeline.models.action_head import HeadContext
from pvi_pipeline.models.injection.base import InjectionMethod


class PVIInjection(InjectionMethod):
    name = "pvi"

    def build(self) -> None:
        self.aux_projector = self.make_aux_projector(
            self.cfg.backbone_embedding_dim, zero_when_zero_init=True
        )
        self.branch = self.make_branch()
        self.injectors = self.make_injectors()

    def copy_from_base(self) -> None:
        self.copy_dit(self.branch)

    def frozen_modules(self) -> list[str]:
        return ["head.model", *self.FROZEN_VL_STACK, *self.UNUSED_BRANCH_HEAD, *super().frozen_modules()]

    def encode_aux(self, batch: Mapping[str, Any]) -> Tensor:
        return self.aux_projector(self.batch_aux(batch))  # (B, L, 2048)

    def velocity(self, ctx: HeadContext, aux: Tensor, x_t: Tensor, tau: Tensor) -> Tensor:
        h0 = self.head.sequence(ctx, x_t, tau)  # shared initial tokens (B, M, D)
        temb = self.branch.timestep_encoder(tau)
        copy_states = self.branch.run_blocks(h0, aux, temb)  # h_copy_i, i = 1..N
        residuals = [inject(h) for inject, h in zip(self.injectors, copy_states, strict=True)]
        out = self.head.model(h0, ctx.vl_tokens, tau, context_mask=ctx.vl_mask, block_residuals=residuals)
        return self.head.decode(ctx, out)
