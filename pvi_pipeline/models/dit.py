"""GR00T N1.5 DiT ("action expert", `action_head.model`) and the VL self-attention stack.

Module and parameter names follow the diffusers classes N1.5 is built from (Attention,
FeedForward, Timesteps, TimestepEmbedding), so N1.5 checkpoint keys load by name
(reference: docs/reference/groot_n15_action_head.md §1, §2.2, §5.1).

Injection is a set of named, optional forward arguments (diffusers ControlNet style); the
injection methods never patch these modules:

* `block_residuals[i]` is added to the output of block i;
* `extra_context[i]` is concatenated (sequence axis) to the cross-attention context of block i;
* `aux_kv[i] = (k, v)` adds a second attention term softmax(Q k^T / sqrt(d)) v in block i.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from pvi_pipeline.models.config import ActionHeadConfig


def _split_heads(x: Tensor, heads: int) -> Tensor:
    B, N, C = x.shape
    return x.view(B, N, heads, C // heads).transpose(1, 2)  # (B, heads, N, head_dim)


class Attention(nn.Module):
    """diffusers `Attention` subset: to_q / to_k / to_v / to_out.0 with bias, SDPA, no qk-norm."""

    def __init__(self, query_dim: int, heads: int, dim_head: int, dropout: float, context_dim: int | None):
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.to_q = nn.Linear(query_dim, inner)
        self.to_k = nn.Linear(context_dim or query_dim, inner)
        self.to_v = nn.Linear(context_dim or query_dim, inner)
        self.to_out = nn.ModuleList([nn.Linear(inner, query_dim), nn.Dropout(dropout)])

    def forward(
        self,
        x: Tensor,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
        aux_kv: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """x [B, N, D]; context [B, S, Dc] (None: self-attention); context_mask [B, S] bool on the keys."""
        B, N, _ = x.shape
        kv_in = x if context is None else context
        q = _split_heads(self.to_q(x), self.heads)  # (B, h, N, d)
        k = _split_heads(self.to_k(kv_in), self.heads)  # (B, h, S, d)
        v = _split_heads(self.to_v(kv_in), self.heads)
        mask = None if context_mask is None else context_mask[:, None, None, :]  # (B, 1, 1, S)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        if aux_kv is not None:  # ControlVLA-style decoupled term, added before the output projection
            kz = _split_heads(aux_kv[0], self.heads)
            vz = _split_heads(aux_kv[1], self.heads)
            out = out + F.scaled_dot_product_attention(q, kz, vz)
        out = out.transpose(1, 2).reshape(B, N, -1)  # (B, N, h*d)
        return self.to_out[1](self.to_out[0](out))


class GELU(nn.Module):
    """diffusers `GELU` activation module: a Linear (`proj`) followed by tanh-approximate GELU."""

    def __init__(self, dim_in: int, dim_out: int):
        super().__init__()
        self.proj = nn.Linear(dim_in, dim_out)

    def forward(self, x: Tensor) -> Tensor:
        return F.gelu(self.proj(x), approximate="tanh")


class FeedForward(nn.Module):
    """diffusers `FeedForward` ("gelu-approximate", final_dropout): net = [GELU, Drop, Linear, Drop]."""

    def __init__(self, dim: int, mult: int, dropout: float):
        super().__init__()
        inner = dim * mult
        self.net = nn.ModuleList(
            [GELU(dim, inner), nn.Dropout(dropout), nn.Linear(inner, dim), nn.Dropout(dropout)]
        )

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.net:
            x = layer(x)
        return x


class AdaLayerNorm(nn.Module):
    """LN_noaffine(x) * (1 + scale) + shift with (scale, shift) = Linear(SiLU(temb)) (scale first)."""

    def __init__(self, dim: int):
        super().__init__()
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, eps=1e-5, elementwise_affine=False)

    def forward(self, x: Tensor, temb: Tensor) -> Tensor:
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=1)  # (B, D) each
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class BasicTransformerBlock(nn.Module):
    """One attention (cross or self) + FFN, pre-norm, no gating.

    h <- h + Drop(Attn(norm1(h))); h <- h + FFN(norm3(h)). With `ada_norm` (DiT) norm1 is AdaLayerNorm
    on temb and norm3 has no affine params; without it (VL stack) both are affine LayerNorms.
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        dim_head: int,
        dropout: float,
        context_dim: int | None,
        ada_norm: bool,
        ff_mult: int = 4,
    ):
        super().__init__()
        self.ada_norm = ada_norm
        self.norm1 = AdaLayerNorm(dim) if ada_norm else nn.LayerNorm(dim, eps=1e-5)
        self.attn1 = Attention(dim, heads, dim_head, dropout, context_dim)
        self.norm3 = nn.LayerNorm(dim, eps=1e-5, elementwise_affine=not ada_norm)
        self.ff = FeedForward(dim, ff_mult, dropout)
        self.final_dropout = nn.Dropout(dropout)

    def forward(
        self,
        hidden: Tensor,
        temb: Tensor | None = None,
        context: Tensor | None = None,
        context_mask: Tensor | None = None,
        aux_kv: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        normed = self.norm1(hidden, temb) if self.ada_norm else self.norm1(hidden)
        hidden = hidden + self.final_dropout(self.attn1(normed, context, context_mask, aux_kv))
        return hidden + self.ff(self.norm3(hidden))


def timestep_sinusoid(timesteps: Tensor, channels: int = 256) -> Tensor:
    """diffusers Timesteps(channels, flip_sin_to_cos=True, downscale_freq_shift=1): [cos, sin]."""
    half = channels // 2
    exponent = (
        -math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=timesteps.device) / (half - 1)
    )
    args = timesteps.float()[:, None] * exponent.exp()[None]  # (B, half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class TimestepEmbedding(nn.Module):
    def __init__(self, in_channels: int, dim: int):
        super().__init__()
        self.linear_1 = nn.Linear(in_channels, dim)
        self.linear_2 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear_2(F.silu(self.linear_1(x)))


class TimestepEncoder(nn.Module):
    """Integer bucket tau [B] -> temb [B, D] (shared by every block and the output head)."""

    channels = 256

    def __init__(self, dim: int):
        super().__init__()
        self.timestep_embedder = TimestepEmbedding(self.channels, dim)

    def forward(self, timesteps: Tensor) -> Tensor:
        dtype = self.timestep_embedder.linear_1.weight.dtype
        return self.timestep_embedder(timestep_sinusoid(timesteps, self.channels).to(dtype))


class DiT(nn.Module):
    """`action_head.model`: timestep encoder, interleaved cross/self blocks, AdaLN-out head.

    forward(hidden [B, M, D], context [B, S, Dvl], timestep [B] long) -> [B, M, hidden_size].
    """

    def __init__(self, cfg: ActionHeadConfig):
        super().__init__()
        self.cfg = cfg
        dim = cfg.inner_dim
        self.gradient_checkpointing = False
        self.timestep_encoder = TimestepEncoder(dim)
        self.transformer_blocks = nn.ModuleList(
            [
                BasicTransformerBlock(
                    dim,
                    cfg.num_attention_heads,
                    cfg.attention_head_dim,
                    cfg.dropout,
                    cfg.backbone_embedding_dim if self.is_cross_block(i) else None,
                    ada_norm=True,
                    ff_mult=cfg.ff_mult,
                )
                for i in range(cfg.num_layers)
            ]
        )
        self.norm_out = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.proj_out_1 = nn.Linear(dim, 2 * dim)
        self.proj_out_2 = nn.Linear(dim, cfg.hidden_size)

    def is_cross_block(self, index: int) -> bool:
        return not (self.cfg.interleave_self_attention and index % 2 == 1)

    @property
    def cross_block_indices(self) -> list[int]:
        return [i for i in range(self.cfg.num_layers) if self.is_cross_block(i)]

    def run_blocks(
        self,
        hidden: Tensor,
        context: Tensor,
        temb: Tensor,
        *,
        context_mask: Tensor | None = None,
        block_residuals: Sequence[Tensor | None] | None = None,
        extra_context: Sequence[Tensor | None] | None = None,
        aux_kv: Sequence[tuple[Tensor, Tensor] | None] | None = None,
    ) -> list[Tensor]:
        """Run the blocks; returns the hidden state after each block (residual included), [B, M, D]."""
        states = []
        for i, block in enumerate(self.transformer_blocks):
            ctx, ctx_mask, kv = None, None, None
            if self.is_cross_block(i):
                ctx, ctx_mask = context, context_mask
                extra = None if extra_context is None else extra_context[i]
                if extra is not None:
                    ctx = torch.cat([context, extra.to(context.dtype)], dim=1)  # (B, S + L, Dvl)
                    if ctx_mask is not None:
                        ones = torch.ones(extra.shape[:2], dtype=torch.bool, device=extra.device)
                        ctx_mask = torch.cat([ctx_mask, ones], dim=1)
                kv = None if aux_kv is None else aux_kv[i]
            if self.gradient_checkpointing and torch.is_grad_enabled():
                hidden = checkpoint(block, hidden, temb, ctx, ctx_mask, kv, use_reentrant=False)
            else:
                hidden = block(hidden, temb, ctx, ctx_mask, kv)
            residual = None if block_residuals is None else block_residuals[i]
            if residual is not None:
                hidden = hidden + residual
            states.append(hidden)
        return states

    def output_head(self, hidden: Tensor, temb: Tensor) -> Tensor:
        shift, scale = self.proj_out_1(F.silu(temb)).chunk(2, dim=1)  # (shift, scale): reverse of AdaLN
        return self.proj_out_2(self.norm_out(hidden) * (1 + scale[:, None]) + shift[:, None])

    def forward(
        self,
        hidden: Tensor,
        context: Tensor,
        timestep: Tensor,
        *,
        context_mask: Tensor | None = None,
        block_residuals: Sequence[Tensor | None] | None = None,
        extra_context: Sequence[Tensor | None] | None = None,
        aux_kv: Sequence[tuple[Tensor, Tensor] | None] | None = None,
    ) -> Tensor:
        temb = self.timestep_encoder(timestep)  # (B, D)
        states = self.run_blocks(
            hidden,
            context,
            temb,
            context_mask=context_mask,
            block_residuals=block_residuals,
            extra_context=extra_context,
            aux_kv=aux_kv,
        )
        return self.output_head(states[-1], temb)  # (B, M, hidden_size)


class SelfAttentionTransformer(nn.Module):
    """`action_head.vl_self_attention`: pre-LN self-attention blocks at the VLM width, no mask by default."""

    def __init__(self, cfg: ActionHeadConfig):
        super().__init__()
        dim = cfg.vl_num_attention_heads * cfg.vl_attention_head_dim
        self.transformer_blocks = nn.ModuleList(
            [
                BasicTransformerBlock(
                    dim,
                    cfg.vl_num_attention_heads,
                    cfg.vl_attention_head_dim,
                    cfg.vl_dropout,
                    None,
                    ada_norm=False,
                    ff_mult=cfg.ff_mult,
                )
                for _ in range(cfg.vl_num_layers)
            ]
        )

    def forward(self, hidden: Tensor, mask: Tensor | None = None) -> Tensor:
        """hidden [B, S, D]; mask [B, S] bool (True = real token) masks the keys, or None."""
        for block in self.transformer_blocks:
            hidden = block(hidden, None, None, mask)
        return hidden
