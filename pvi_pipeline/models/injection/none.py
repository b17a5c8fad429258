"""`none`: the baseline fine-tune. The whole action head trains (DiT, encoders/decoder, future
tokens, position embedding, vlln, vl_self_attention); the VLM is outside the head and frozen.
Aux features, if the batch has any, are ignored.
"""

from __future__ import annotations

from torch import Tensor

from pvi_pipeline.models.action_head import HeadContext
from pvi_pipeline.models.injection.base import InjectionMethod


class NoneInjection(InjectionMethod):
    name = "none"

    def velocity(self, ctx: HeadContext, aux: None, x_t: Tensor, tau: Tensor) -> Tensor:
        return self.head.velocity(ctx, x_t, tau)
