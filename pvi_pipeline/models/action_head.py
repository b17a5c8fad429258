"""GR00T N1.5 flow-matching action head (`action_head.*`), for a robot with unpadded state/action.

    cfg = ActionHeadConfig.preset("tiny")
    head = FlowMatchingActionHead(cfg)
    loss, metrics = head.loss(batch)           # batch: pvi_pipeline.schemas.keys names
    actions = head.sample(batch, steps=4)      # [B, H, action_dim]

Data flow (docs/reference/groot_n15_action_head.md §1-2): vl_embs [B, S, 2048] -> vlln -> vl_self_attention -> DiT cross-attention
K/V. state [B, 14] (low-dim mode: ++ environment_state [B, E]) -> pad 64 -> state_encoder -> 1 token; noisy actions [B, 16, 32] + bucket tau ->
action_encoder (+ position_embedding) -> 16 tokens; DiT input = [state, future tokens, actions]
[B, 49, 1536]; DiT output [B, 49, 1024] -> action_decoder -> last 16 tokens = velocity [B, 16, 32].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pvi_pipeline.models import flow_matching as fm
from pvi_pipeline.models.config import ActionHeadConfig
from pvi_pipeline.models.dit import DiT, SelfAttentionTransformer
from pvi_pipeline.models.embodiment import CategorySpecificMLP, MultiEmbodimentActionEncoder
from pvi_pipeline.schemas import keys

# velocity(x_t [B, H, A_max], tau [B] long) -> predicted velocity [B, H, A_max]
VelocityFn = Callable[[Tensor, Tensor], Tensor]


@dataclass
class HeadContext:
    """Per-batch tensors computed once and shared by every denoising step and every branch.

    vl_tokens [B, S, Dvl] (after vlln + vl_self_attention); vl_mask [B, S] bool or None (None when
    the config ignores the mask, as N1.5 does); state_tokens [B, 1, D]; embodiment_id [B] long;
    action [B, H, A_max] and loss_mask [B, H, A_max] (training only).
    """

    vl_tokens: Tensor
    vl_mask: Tensor | None
    state_tokens: Tensor
    embodiment_id: Tensor
    action: Tensor | None = None
    loss_mask: Tensor | None = None
    estimate_loss: Tensor | None = None  # training, env_state_estimate > 0: MSE of the estimate

    @property
    def batch_size(self) -> int:
        return self.state_tokens.shape[0]


class FlowMatchingActionHead(nn.Module):
    """N1.5 action head; parameter names match the checkpoint's `action_head.*` keys (docs/reference/groot_n15_action_head.md §5.1)."""

    def __init__(self, cfg: ActionHeadConfig):
        super().__init__()
        self.cfg = cfg
        D, n = cfg.input_embedding_dim, cfg.max_num_embodiments
        self.model = DiT(cfg)
        std = cfg.embodiment_init_std
        self.state_encoder = CategorySpecificMLP(n, cfg.max_state_dim, cfg.hidden_size, D, std)
        self.action_encoder = MultiEmbodimentActionEncoder(cfg.max_action_dim, D, n, std)
        self.action_decoder = CategorySpecificMLP(
            n, cfg.hidden_size, cfg.hidden_size, cfg.max_action_dim, std
        )
        self.future_tokens = nn.Embedding(cfg.num_target_vision_tokens, D)
        nn.init.normal_(self.future_tokens.weight, mean=0.0, std=0.02)
        if cfg.add_pos_embed:
            self.position_embedding = nn.Embedding(cfg.max_seq_len, D)
            nn.init.normal_(self.position_embedding.weight, mean=0.0, std=0.02)
        if cfg.use_vlln:
            self.vlln = nn.LayerNorm(cfg.backbone_embedding_dim)
            self.vl_self_attention = SelfAttentionTransformer(cfg)
        else:
            self.vlln = nn.Identity()
            self.vl_self_attention = nn.Identity()
        if cfg.env_state_estimate and cfg.env_estimator == "flat":
            self.env_estimator = FlatEnvStateEstimator(
                cfg.backbone_embedding_dim, cfg.env_state_estimate, cfg.vl_positions
            )
        elif cfg.env_state_estimate:
            self.env_estimator = EnvStateEstimator(cfg.backbone_embedding_dim, cfg.env_state_estimate)
        if cfg.vl_positions:
            self.vl_position_embedding = nn.Embedding(cfg.vl_positions, cfg.backbone_embedding_dim)
            nn.init.normal_(self.vl_position_embedding.weight, mean=0.0, std=0.02)

    # ---- inputs -------------------------------------------------------------------------------
    def pad_state(self, state: Tensor) -> Tensor:
        """state [B, S (+ E)] -> [B, 1, max_state_dim] (zero-padded; longer states truncated, as N1.5)."""
        cfg = self.cfg
        name = "state" + (" ++ environment_state" if cfg.env_state_dim else "")
        name += " ++ estimated environment_state" if cfg.env_state_estimate else ""
        _check_width(name, state, cfg.state_dim + cfg.env_state_dim + cfg.env_state_estimate, ndim=2)
        state = state[:, : self.cfg.max_state_dim]
        return F.pad(state, (0, self.cfg.max_state_dim - state.shape[-1]))[:, None]

    def pad_action(self, action: Tensor) -> Tensor:
        """action [B, H, A] -> [B, H, max_action_dim] (zero-padded)."""
        _check_width("action", action, self.cfg.action_dim, ndim=3)
        if action.shape[1] != self.cfg.action_horizon:
            raise ValueError(
                f"batch['action'] horizon is {action.shape[1]}, expected {self.cfg.action_horizon}"
            )
        return F.pad(action, (0, self.cfg.max_action_dim - action.shape[-1]))

    def loss_mask(self, action: Tensor, step_mask: Tensor | None) -> Tensor:
        """[B, H, max_action_dim] bool: real action dims, times the per-step mask ([B, H] or [B, H, A])."""
        B, H, _ = action.shape
        dims = torch.zeros(self.cfg.max_action_dim, dtype=torch.bool, device=action.device)
        dims[: self.cfg.action_dim] = True
        mask = dims.expand(B, H, -1)
        if step_mask is None:
            return mask
        step_mask = step_mask.to(device=action.device, dtype=torch.bool)
        if step_mask.ndim == 2:
            return mask & step_mask[:, :, None]
        return mask & F.pad(step_mask, (0, self.cfg.max_action_dim - step_mask.shape[-1]))

    def embodiment_ids(self, batch: dict, batch_size: int, device: torch.device) -> Tensor:
        ids = batch.get(keys.B_EMBODIMENT)
        if ids is None:
            return torch.full((batch_size,), self.cfg.default_embodiment_id, dtype=torch.long, device=device)
        ids = torch.as_tensor(ids, device=device).long().reshape(batch_size)
        if ids.min() < 0 or ids.max() >= self.cfg.max_num_embodiments:
            raise ValueError(
                f"batch['embodiment_id'] must lie in [0, {self.cfg.max_num_embodiments}), got {ids.tolist()}"
            )
        return ids

    def vl_stack_frozen(self) -> bool:
        params = list(self.vlln.parameters()) + list(self.vl_self_attention.parameters())
        if self.cfg.vl_positions:
            params += list(self.vl_position_embedding.parameters())
        return all(not p.requires_grad for p in params)

    def vl_position_ids(self, vl_embs: Tensor, real: Tensor | None) -> Tensor:
        """[B, S] long: each token's index counted from the first real one (the VLM pads on the
        left, so an image token keeps its index whatever the instruction's length)."""
        if vl_embs.shape[1] > self.cfg.vl_positions:
            raise ValueError(
                f"batch['vl_embs'] has {vl_embs.shape[1]} tokens; the head has vl_positions={self.cfg.vl_positions}"
            )
        return real_token_positions(vl_embs, real)

    def process_vl(self, vl_embs: Tensor, vl_mask: Tensor | None, real: Tensor | None = None) -> Tensor:
        """vlln (+ position embeddings) + vl_self_attention: [B, S, Dvl] -> [B, S, Dvl]. No grad
        when all are frozen. `vl_mask`: the attention mask (None as N1.5); `real`: the batch's
        mask of real tokens, which places the position embeddings."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.vl_stack_frozen()):
            hidden = self.vlln(vl_embs)
            if self.cfg.vl_positions:
                hidden = hidden + self.vl_position_embedding(self.vl_position_ids(vl_embs, real))
            if isinstance(self.vl_self_attention, SelfAttentionTransformer):
                return self.vl_self_attention(hidden, vl_mask)
            return self.vl_self_attention(hidden)

    def encode_context(self, batch: dict, *, training: bool) -> HeadContext:
        """Everything that does not depend on the denoising step, computed once per batch."""
        state = batch[keys.B_STATE]
        B, device = state.shape[0], state.device
        dtype = self.future_tokens.weight.dtype
        vl_embs = batch[keys.B_VL_EMBS].to(dtype)
        _check_width("vl_embs", vl_embs, self.cfg.backbone_embedding_dim, ndim=3)
        if self.cfg.env_state_dim:  # low-dim mode: the object poses ride in the state token
            if keys.B_ENV_STATE not in batch:
                raise ValueError(
                    f"the head has env_state_dim={self.cfg.env_state_dim}: batch[{keys.B_ENV_STATE!r}] is missing"
                )
            state = torch.cat([state, batch[keys.B_ENV_STATE].to(state.device, state.dtype)], dim=-1)
        batch_mask = batch.get(keys.B_VL_MASK)
        if batch_mask is not None:
            batch_mask = batch_mask.to(device=device, dtype=torch.bool)
        vl_mask = batch_mask if self.cfg.use_vl_mask else None
        emb_id = self.embodiment_ids(batch, B, device)
        vl_tokens = self.process_vl(vl_embs, vl_mask, batch_mask)
        estimate_loss = None
        if self.cfg.env_state_estimate:  # the object state from the tokens, fed as low-dim mode feeds it
            estimate = self.env_estimator(vl_tokens, batch_mask)
            state = torch.cat([state, estimate.to(state.dtype)], dim=-1)
            if training:
                if keys.B_ENV_STATE not in batch:
                    raise ValueError(
                        f"the head estimates environment_state (env_state_estimate={self.cfg.env_state_estimate}): "
                        f"training needs batch[{keys.B_ENV_STATE!r}] as its target"
                    )
                target = batch[keys.B_ENV_STATE].to(estimate.device, estimate.dtype)
                _check_width("environment_state", target, self.cfg.env_state_estimate, ndim=2)
                estimate_loss = F.mse_loss(estimate, target)
        ctx = HeadContext(
            vl_tokens=vl_tokens,
            vl_mask=vl_mask,
            state_tokens=self.state_encoder(self.pad_state(state.to(dtype)), emb_id),  # (B, 1, D)
            embodiment_id=emb_id,
            estimate_loss=estimate_loss,
        )
        if training:
            action = self.pad_action(batch[keys.B_ACTION].to(dtype))
            ctx.action = action
            ctx.loss_mask = self.loss_mask(action, batch.get(keys.B_ACTION_MASK))
        return ctx

    # ---- one denoising evaluation ---------------------------------------------------------------
    def sequence(self, ctx: HeadContext, x_t: Tensor, tau: Tensor) -> Tensor:
        """DiT input [B, 1 + F + H, D] = [state token, future tokens, action tokens (+ position)]."""
        action_tokens = self.action_encoder(x_t, tau, ctx.embodiment_id)  # (B, H, D)
        if self.cfg.add_pos_embed:
            action_tokens = action_tokens + self.position_embedding.weight[: action_tokens.shape[1]][None]
        future = self.future_tokens.weight[None].expand(ctx.batch_size, -1, -1)  # (B, F, D)
        return torch.cat([ctx.state_tokens, future, action_tokens], dim=1)

    def decode(self, ctx: HeadContext, dit_out: Tensor) -> Tensor:
        """DiT output [B, M, hidden] -> velocity of the last H tokens [B, H, max_action_dim]."""
        return self.action_decoder(dit_out, ctx.embodiment_id)[:, -self.cfg.action_horizon :]

    def velocity(self, ctx: HeadContext, x_t: Tensor, tau: Tensor, **dit_kwargs) -> Tensor:
        """Base velocity field; `dit_kwargs` are the DiT's optional injection arguments."""
        hidden = self.sequence(ctx, x_t, tau)
        out = self.model(hidden, ctx.vl_tokens, tau, context_mask=ctx.vl_mask, **dit_kwargs)
        return self.decode(ctx, out)

    # ---- flow matching --------------------------------------------------------------------------
    def flow_loss(
        self,
        ctx: HeadContext,
        velocity: VelocityFn,
        *,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        t: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """Masked flow-matching MSE; `noise` [B, H, A_max] and `t` [B] may be given (tests)."""
        action, cfg = ctx.action, self.cfg
        if action is None or ctx.loss_mask is None:
            raise ValueError("flow_loss needs a training context (encode_context(batch, training=True))")
        if noise is None:
            noise = torch.randn(action.shape, generator=generator, device=action.device, dtype=action.dtype)
        if t is None:
            t = fm.sample_time(
                action.shape[0],
                alpha=cfg.noise_beta_alpha,
                beta=cfg.noise_beta_beta,
                noise_s=cfg.noise_s,
                device=action.device,
                generator=generator,
            )
        x_t, target = fm.interpolate(action, noise.to(action.dtype), t)
        tau = fm.time_bucket(t, cfg.num_timestep_buckets)
        pred = velocity(x_t, tau)
        loss = fm.masked_mse(pred, target, ctx.loss_mask)
        if loss.is_meta:  # shape checks on the meta device: no values to report
            return loss, {}
        metrics = {"loss": float(loss.detach()), "t_mean": float(t.mean())}
        if ctx.estimate_loss is not None:  # the total is the loss; its flow part stays comparable
            metrics["flow_loss"] = metrics["loss"]
            metrics["env_estimate_mse"] = float(ctx.estimate_loss.detach())
            loss = loss + cfg.env_estimate_weight * ctx.estimate_loss
            metrics["loss"] = float(loss.detach())
        return loss, metrics

    @torch.no_grad()
    def flow_sample(
        self,
        ctx: HeadContext,
        velocity: VelocityFn,
        *,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        """K-step Euler from x ~ N(0, I) [B, H, A_max]: t_k = k / K, x <- x + v / K. -> [B, H, action_dim]."""
        cfg = self.cfg
        steps = steps or cfg.num_inference_timesteps
        shape = (ctx.batch_size, cfg.action_horizon, cfg.max_action_dim)
        device, dtype = ctx.state_tokens.device, ctx.state_tokens.dtype
        x = (
            noise.to(device, dtype)
            if noise is not None
            else torch.randn(shape, generator=generator, device=device, dtype=dtype)
        )
        for k in range(steps):
            tau = torch.full(
                (ctx.batch_size,), int(k / steps * cfg.num_timestep_buckets), dtype=torch.long, device=device
            )
            x = x + velocity(x, tau).to(dtype) / steps
        return x[..., : cfg.action_dim]

    def loss(self, batch: dict, **kwargs) -> tuple[Tensor, dict[str, float]]:
        ctx = self.encode_context(batch, training=True)
        return self.flow_loss(ctx, lambda x, tau: self.velocity(ctx, x, tau), **kwargs)

    def sample(self, batch: dict, steps: int | None = None, **kwargs) -> Tensor:
        with torch.no_grad():
            ctx = self.encode_context(batch, training=False)
        return self.flow_sample(ctx, lambda x, tau: self.velocity(ctx, x, tau), steps=steps, **kwargs)


class EnvStateEstimator(nn.Module):
    """[B, S, D] VL tokens -> [B, E]: one learned query attends over the real tokens, an MLP reads it."""

    def __init__(self, width: int, out_dim: int, heads: int = 4):
        super().__init__()
        self.query = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.attention = nn.MultiheadAttention(width, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, out_dim))

    def forward(self, tokens: Tensor, real: Tensor | None = None) -> Tensor:
        query = self.query.to(tokens.dtype).expand(tokens.shape[0], -1, -1)
        pad = None if real is None else ~real
        pooled, _ = self.attention(query, tokens, tokens, key_padding_mask=pad, need_weights=False)
        return self.mlp(pooled[:, 0])


class FlatEnvStateEstimator(nn.Module):
    """[B, S, D] VL tokens -> [B, E]: one linear map of all `positions` token slots, each real token
    in the slot of its position (the linear probe's readout: attention pooling averages the
    tokens, while the object's place is in which token holds it)."""

    def __init__(self, width: int, out_dim: int, positions: int):
        super().__init__()
        self.positions = positions
        self.linear = nn.Linear(positions * width, out_dim)

    def forward(self, tokens: Tensor, real: Tensor | None = None) -> Tensor:
        B, S, D = tokens.shape
        if S > self.positions:
            raise ValueError(f"the estimator reads {self.positions} token slots; got {S} tokens")
        ids = real_token_positions(tokens, real)[..., None].expand(B, S, D)
        real_tokens = tokens if real is None else tokens * real[..., None].to(tokens.dtype)
        slots = tokens.new_zeros(B, self.positions, D).scatter_add(1, ids, real_tokens)  # padding adds 0
        return self.linear(slots.flatten(1))


def real_token_positions(tokens: Tensor, real: Tensor | None) -> Tensor:
    """[B, S] long: each token's index counted from the first real one (padding: 0)."""
    B, S = tokens.shape[:2]
    if real is None:
        return torch.arange(S, device=tokens.device).expand(B, S)
    return (real.long().cumsum(-1) - 1).clamp(min=0)


def _check_width(name: str, x: Tensor, expected: int, ndim: int) -> None:
    if x.ndim != ndim or x.shape[-1] != expected:
        raise ValueError(
            f"batch[{name!r}] has shape {tuple(x.shape)}; expected {ndim} dims with last dim {expected}"
        )
