"""`concat`: aux tokens projected to the VLM width (Linear d_E -> 2048, default init) and appended
to the processed VL tokens as the joint cross-attention context of every cross-attention block.
The full action head trains (the DiT must learn to read the longer context).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor

from pvi_pipeline.models.action_head import HeadContext
from pvi_pipeline.models.injection.base import InjectionMethod


class ConcatInjection(InjectionMethod):
    name = "concat"

    def build(self) -> None:
        self.aux_projector = self.make_aux_projector(
            self.cfg.backbone_embedding_dim, zero_when_zero_init=False
        )

    def encode_aux(self, batch: Mapping[str, Any]) -> list[Tensor | None]:
        tokens = self.aux_projector(self.batch_aux(batch))  # (B, L, 2048)
        return [tokens if self.head.model.is_cross_block(i) else None for i in range(self.cfg.num_layers)]

    def velocity(self, ctx: HeadContext, aux: list[Tensor | None], x_t: Tensor, tau: Tensor) -> Tensor:
        return self.head.velocity(ctx, x_t, tau, extra_context=aux)
