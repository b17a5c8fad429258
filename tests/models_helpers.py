"""Shared builders for the models tests (tiny head, synthetic batches, documented N1.5 keys)."""

from __future__ import annotations

import torch

from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead

AUX_DIMS = {"vjepa2": 24, "dinov2": 20}


def tiny_head(seed: int = 0, **overrides) -> FlowMatchingActionHead:
    torch.manual_seed(seed)
    return FlowMatchingActionHead(ActionHeadConfig.preset("tiny", **overrides))


def make_batch(
    batch_size: int = 2, seed: int = 1, vl_tokens: int = 6, aux_dims=None, width: int = 64
) -> dict:
    g = torch.Generator().manual_seed(seed)
    aux_dims = AUX_DIMS if aux_dims is None else aux_dims
    B = batch_size
    mask = torch.ones(B, 16, dtype=torch.bool)
    mask[0, 12:] = False  # chunk ran past the episode end
    vl_mask = torch.ones(B, vl_tokens, dtype=torch.bool)
    vl_mask[1, :2] = False  # left padding
    return {
        "state": torch.randn(B, 14, generator=g),
        "action": torch.randn(B, 16, 14, generator=g),
        "action_mask": mask,
        "vl_embs": torch.randn(B, vl_tokens, width, generator=g),
        "vl_mask": vl_mask,
        "aux": {
            name: torch.randn(B, 5 + i * 3, d, generator=g)
            for i, (name, d) in enumerate(sorted(aux_dims.items()))
        },
    }


def documented_n15_keys(
    *,
    layers: int = 16,
    inner: int = 1536,
    hidden: int = 1024,
    vl_dim: int = 2048,
    vl_layers: int = 4,
    ff_mult: int = 4,
    n_emb: int = 32,
    max_state: int = 64,
    max_action: int = 32,
    future: int = 32,
    max_seq: int = 1024,
) -> dict[str, tuple[int, ...]]:
    """The N1.5 `action_head.*` keys and storage shapes, written out from the reference (§5.1)."""
    k: dict[str, tuple[int, ...]] = {}
    m = "action_head.model."
    k[m + "timestep_encoder.timestep_embedder.linear_1.weight"] = (inner, 256)
    k[m + "timestep_encoder.timestep_embedder.linear_1.bias"] = (inner,)
    k[m + "timestep_encoder.timestep_embedder.linear_2.weight"] = (inner, inner)
    k[m + "timestep_encoder.timestep_embedder.linear_2.bias"] = (inner,)
    for i in range(layers):
        b = f"{m}transformer_blocks.{i}."
        kv_in = vl_dim if i % 2 == 0 else inner
        k[b + "norm1.linear.weight"] = (2 * inner, inner)
        k[b + "norm1.linear.bias"] = (2 * inner,)
        for proj, din in (("to_q", inner), ("to_k", kv_in), ("to_v", kv_in), ("to_out.0", inner)):
            k[f"{b}attn1.{proj}.weight"] = (inner, din)
            k[f"{b}attn1.{proj}.bias"] = (inner,)
        k[b + "ff.net.0.proj.weight"] = (ff_mult * inner, inner)
        k[b + "ff.net.0.proj.bias"] = (ff_mult * inner,)
        k[b + "ff.net.2.weight"] = (inner, ff_mult * inner)
        k[b + "ff.net.2.bias"] = (inner,)
    k[m + "proj_out_1.weight"] = (2 * inner, inner)
    k[m + "proj_out_1.bias"] = (2 * inner,)
    k[m + "proj_out_2.weight"] = (hidden, inner)
    k[m + "proj_out_2.bias"] = (hidden,)
    h = "action_head."
    for name, (din, dh, dout) in {
        "state_encoder": (max_state, hidden, inner),
        "action_decoder": (hidden, hidden, max_action),
    }.items():
        k[f"{h}{name}.layer1.W"] = (n_emb, din, dh)
        k[f"{h}{name}.layer1.b"] = (n_emb, dh)
        k[f"{h}{name}.layer2.W"] = (n_emb, dh, dout)
        k[f"{h}{name}.layer2.b"] = (n_emb, dout)
    for name, (din, dout) in {
        "W1": (max_action, inner),
        "W2": (2 * inner, inner),
        "W3": (inner, inner),
    }.items():
        k[f"{h}action_encoder.{name}.W"] = (n_emb, din, dout)
        k[f"{h}action_encoder.{name}.b"] = (n_emb, dout)
    k[h + "future_tokens.weight"] = (future, inner)
    k[h + "position_embedding.weight"] = (max_seq, inner)
    k[h + "vlln.weight"] = (vl_dim,)
    k[h + "vlln.bias"] = (vl_dim,)
    for j in range(vl_layers):
        b = f"{h}vl_self_attention.transformer_blocks.{j}."
        for norm in ("norm1", "norm3"):
            k[f"{b}{norm}.weight"] = (vl_dim,)
            k[f"{b}{norm}.bias"] = (vl_dim,)
        for proj in ("to_q", "to_k", "to_v", "to_out.0"):
            k[f"{b}attn1.{proj}.weight"] = (vl_dim, vl_dim)
            k[f"{b}attn1.{proj}.bias"] = (vl_dim,)
        k[b + "ff.net.0.proj.weight"] = (ff_mult * vl_dim, vl_dim)
        k[b + "ff.net.0.proj.bias"] = (ff_mult * vl_dim,)
        k[b + "ff.net.2.weight"] = (vl_dim, ff_mult * vl_dim)
        k[b + "ff.net.2.bias"] = (vl_dim,)
    return k


TINY_KEY_DIMS = dict(layers=4, inner=64, hidden=64, vl_dim=64, vl_layers=1, future=4, max_seq=64)
