"""`referencenet`: ReferenceNet-style parallel DiT copy (paper §4.1 (3)).

* aux_projector: Linear(d_E -> 1536) per encoder (default init): the branch's input sequence is the
  projected aux tokens [B, L, 1536] instead of the state-action tokens; the branch keeps the VL
  cross-attention and its own (copied) timestep encoder.
* reference_projectors: one Linear(1536 -> 2048) per main cross-attention block i; the branch's
  hidden state at the end of the block pair (i, i + 1) is projected and concatenated to the VL tokens
  as that main block's cross-attention context (ReferenceNet's feature concatenation). Pairing with
  the following self-attention block uses every branch block.

Main DiT and branch train jointly; vlln / vl_self_attention and the copy's output head are frozen.
This reproduces the paper's table (branch 0.571 | 0.578 B). No zero-init layer: appended tokens
change the attention even when zero, so there is no exact step-0 equivalence to protect.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from pvi_pipeline.models.action_head import HeadContext
from pvi_pipeline.models.injection.base import InjectionMethod


class ReferenceNetInjection(InjectionMethod):
    name = "referencenet"

    def build(self) -> None:
        D, Dvl = self.cfg.inner_dim, self.cfg.backbone_embedding_dim
        self.aux_projector = self.make_aux_projector(D, zero_when_zero_init=False)
        self.branch = self.make_branch()
        cross = [i for i in range(self.cfg.num_layers) if self.branch.is_cross_block(i)]
        self.reference_projectors = nn.ModuleDict({str(i): nn.Linear(D, Dvl) for i in cross})

    def copy_from_base(self) -> None:
        self.copy_dit(self.branch)

    def frozen_modules(self) -> list[str]:
        return [*self.FROZEN_VL_STACK, *self.UNUSED_BRANCH_HEAD, *super().frozen_modules()]

    def source_block(self, i: int) -> int:
        """Branch block whose output feeds main cross block i: the end of the pair (i, i + 1)."""
        nxt = i + 1
        return nxt if nxt < self.cfg.num_layers and not self.branch.is_cross_block(nxt) else i

    def encode_aux(self, batch: Mapping[str, Any]) -> Tensor:
        return self.aux_projector(self.batch_aux(batch))  # (B, L, D)

    def velocity(self, ctx: HeadContext, aux: Tensor, x_t: Tensor, tau: Tensor) -> Tensor:
        temb = self.branch.timestep_encoder(tau)
        ref_states = self.branch.run_blocks(
            aux, ctx.vl_tokens, temb, context_mask=ctx.vl_mask
        )  # (B, L, D) each
        extra: list[Tensor | None] = [None] * self.cfg.num_layers
        for key, proj in self.reference_projectors.items():
            i = int(key)
            extra[i] = proj(ref_states[self.source_block(i)])  # (B, L, Dvl)
        return self.head.velocity(ctx, x_t, tau, extra_context=extra)
