"""Action-head configuration: GR00T N1.5 dimensions and a tiny CPU preset.

Field names follow N1.5's `action_head_cfg` / `diffusion_model_cfg` / `vl_self_attention_cfg`
(reference: docs/reference/groot_n15_action_head.md §0.3), with one renaming: N1.5's
`action_dim` (32, the padded width) is `max_action_dim` here, and `state_dim` / `action_dim` are the
robot's real, unpadded widths (14 for bimanual ALOHA). The head pads inputs internally.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from pvi_pipeline.schemas import keys


@dataclass(frozen=True)
class ActionHeadConfig:
    # Robot interface (unpadded). The head pads state to max_state_dim and actions to max_action_dim.
    state_dim: int = keys.STATE_DIM
    action_dim: int = keys.ACTION_DIM
    action_horizon: int = keys.ACTION_HORIZON
    max_state_dim: int = 64
    max_action_dim: int = 32
    max_num_embodiments: int = 32
    # Embodiment slot used when a batch has no embodiment_id (N1.5's `new_embodiment` tag is slot 31).
    default_embodiment_id: int = 0
    # Low-dim mode: width E of batch['environment_state'] (object poses), concatenated after the
    # robot state inside the same padded state vector, so state_dim + env_state_dim must fit
    # max_state_dim. 0: the head reads no environment state. Adds no parameter (the state
    # encoder always reads max_state_dim inputs), so N1.5 weights load either way.
    env_state_dim: int = 0
    # Estimated environment state: width E of an object state the head predicts from its VL
    # tokens (`env_estimator`: a learned query attending over them, then an MLP) and feeds with
    # the robot state, as low-dim mode feeds the true one. Trained against the cache's
    # environment_state (an MSE added to the flow loss, weighted by env_estimate_weight), so it
    # needs no environment state at inference: a vision-only policy. 0: none.
    env_state_estimate: int = 0
    env_estimate_weight: float = 1.0
    # The estimator's readout: "attention" (one learned query pools the tokens, then an MLP) or
    # "flat" (one linear map of every token slot, placed by vl_positions: the readout of the
    # linear probe that finds the objects in the cached tokens; needs vl_positions).
    env_estimator: str = "attention"

    # Widths. input_embedding_dim must equal the DiT inner width (heads x head_dim).
    hidden_size: int = 1024  # DiT output width = action-decoder input width
    input_embedding_dim: int = 1536
    backbone_embedding_dim: int = 2048  # VLM token width = DiT cross-attention K/V input

    # DiT (`action_head.model`).
    num_layers: int = 16
    num_attention_heads: int = 32
    attention_head_dim: int = 48
    dropout: float = 0.2
    interleave_self_attention: bool = True  # even blocks cross-attention, odd blocks self-attention
    ff_mult: int = 4

    # Future tokens (N1.5 config name: num_target_vision_tokens) and action position embedding.
    num_target_vision_tokens: int = 32
    max_seq_len: int = 1024
    add_pos_embed: bool = True

    # VL stack: vlln (LayerNorm) + vl_self_attention (width must equal backbone_embedding_dim).
    use_vlln: bool = True
    vl_num_layers: int = 4
    vl_num_attention_heads: int = 32
    vl_attention_head_dim: int = 64
    vl_dropout: float = 0.2
    # N1.5 passes the VL mask to the DiT but ignores it (docs/reference/groot_n15_action_head.md §2.3); False reproduces that.
    use_vl_mask: bool = False
    # Learned position embeddings (`vl_position_embedding`, one per real-token position, counted
    # from the first unpadded token) added to the VL tokens after vlln. 0: none, as N1.5, whose
    # VLM's tokens already say where they came from. The DiT's cross-attention is blind to token
    # order, and the tiny random VLM's tokens carry their position weakly: measured, a vision base
    # without them picks the press_button arm at chance (docs/results.md §2).
    vl_positions: int = 0

    # Init std of the embodiment-specific W matrices. N1.5 uses 0.02 whatever the width, which
    # its checkpoint overwrites anyway; trained from scratch at small width it leaves the noisy
    # action input ~1000x weaker than the attention path, and the head learns to ignore it
    # (loss stuck at ~1.0, measured). None: N(0, 1/fan_in).
    embodiment_init_std: float | None = 0.02

    # Flow matching (docs/reference/groot_n15_action_head.md §2.5; t = 1 is clean data).
    noise_beta_alpha: float = 1.5
    noise_beta_beta: float = 1.0
    noise_s: float = 0.999
    num_timestep_buckets: int = 1000
    num_inference_timesteps: int = 4

    def __post_init__(self) -> None:
        inner = self.num_attention_heads * self.attention_head_dim
        if inner != self.input_embedding_dim:
            raise ValueError(
                f"ActionHeadConfig: num_attention_heads x attention_head_dim = {inner} must equal "
                f"input_embedding_dim = {self.input_embedding_dim}"
            )
        vl_inner = self.vl_num_attention_heads * self.vl_attention_head_dim
        if self.use_vlln and self.vl_num_layers > 0 and vl_inner != self.backbone_embedding_dim:
            raise ValueError(
                f"ActionHeadConfig: vl_num_attention_heads x vl_attention_head_dim = {vl_inner} must "
                f"equal backbone_embedding_dim = {self.backbone_embedding_dim}"
            )
        if self.state_dim > self.max_state_dim or self.action_dim > self.max_action_dim:
            raise ValueError(
                f"ActionHeadConfig: state_dim/action_dim ({self.state_dim}/{self.action_dim}) exceed "
                f"max_state_dim/max_action_dim ({self.max_state_dim}/{self.max_action_dim})"
            )
        extra = self.env_state_dim + self.env_state_estimate
        if (
            min(self.env_state_dim, self.env_state_estimate) < 0
            or self.state_dim + extra > self.max_state_dim
        ):
            raise ValueError(
                f"ActionHeadConfig: state_dim + env_state_dim + env_state_estimate ({self.state_dim} + "
                f"{self.env_state_dim} + {self.env_state_estimate}) must lie in [state_dim, max_state_dim "
                f"= {self.max_state_dim}]: the environment state shares the padded state vector"
            )
        if self.env_estimator not in ("attention", "flat"):
            raise ValueError(
                f"ActionHeadConfig: env_estimator must be 'attention' or 'flat', got {self.env_estimator!r}"
            )
        if self.env_estimator == "flat" and self.env_state_estimate and not self.vl_positions:
            raise ValueError(
                "ActionHeadConfig: env_estimator 'flat' places the tokens by vl_positions; set it"
            )
        if self.vl_positions < 0:
            raise ValueError(f"ActionHeadConfig: vl_positions must be >= 0, got {self.vl_positions}")
        if self.action_horizon > self.max_seq_len:
            raise ValueError("ActionHeadConfig: action_horizon exceeds max_seq_len")

    @property
    def inner_dim(self) -> int:
        return self.num_attention_heads * self.attention_head_dim

    @property
    def sequence_length(self) -> int:
        """Tokens entering the DiT: 1 state + future tokens + action_horizon action tokens."""
        return 1 + self.num_target_vision_tokens + self.action_horizon

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionHeadConfig:
        return cls(**_checked(data))

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> ActionHeadConfig:
        """`groot-n1.5` (exact N1.5 dimensions) or `tiny` (CPU); any field can be overridden."""
        if name not in PRESETS:
            raise ValueError(f"unknown action-head preset {name!r}; known presets: {sorted(PRESETS)}")
        values = {**PRESETS[name], **_checked(overrides)}
        # A new VLM width alone resizes the VL stack's heads (it runs at the VLM width).
        if "backbone_embedding_dim" in overrides and "vl_attention_head_dim" not in overrides:
            heads = values.get("vl_num_attention_heads", 32)
            if values["backbone_embedding_dim"] % heads == 0:
                values["vl_attention_head_dim"] = values["backbone_embedding_dim"] // heads
        return cls(**values)

    @classmethod
    def from_groot_config(cls, config: dict[str, Any], **overrides: Any) -> ActionHeadConfig:
        """Read a GR00T N1.5 `config.json` (its `action_head_cfg` with nested DiT / VL configs)."""
        head = config.get("action_head_cfg", config)
        dit = head.get("diffusion_model_cfg", {})
        vl = head.get("vl_self_attention_cfg", {})
        fields: dict[str, Any] = {
            "action_horizon": head.get("action_horizon", 16),
            "max_state_dim": head.get("max_state_dim", 64),
            "max_action_dim": head.get("max_action_dim", head.get("action_dim", 32)),
            "hidden_size": head.get("hidden_size", 1024),
            "input_embedding_dim": head.get("input_embedding_dim", 1536),
            "backbone_embedding_dim": head.get("backbone_embedding_dim", 2048),
            "num_target_vision_tokens": head.get("num_target_vision_tokens", 32),
            "max_seq_len": head.get("max_seq_len", 1024),
            "add_pos_embed": head.get("add_pos_embed", True),
            "use_vlln": head.get("use_vlln", True),
            "max_num_embodiments": head.get("max_num_embodiments", 32),
            "noise_beta_alpha": head.get("noise_beta_alpha", 1.5),
            "noise_beta_beta": head.get("noise_beta_beta", 1.0),
            "noise_s": head.get("noise_s", 0.999),
            "num_timestep_buckets": head.get("num_timestep_buckets", 1000),
            "num_inference_timesteps": head.get("num_inference_timesteps", 4),
            "num_layers": dit.get("num_layers", 16),
            "num_attention_heads": dit.get("num_attention_heads", 32),
            "attention_head_dim": dit.get("attention_head_dim", 48),
            "dropout": dit.get("dropout", 0.2),
            "interleave_self_attention": dit.get("interleave_self_attention", True),
            "vl_num_layers": vl.get("num_layers", 4),
            "vl_num_attention_heads": vl.get("num_attention_heads", 32),
            "vl_attention_head_dim": vl.get("attention_head_dim", 64),
            "vl_dropout": vl.get("dropout", 0.2),
        }
        return cls(**{**fields, **_checked(overrides)})


def _checked(values: dict[str, Any]) -> dict[str, Any]:
    known = {f.name for f in dataclasses.fields(ActionHeadConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown ActionHeadConfig field(s) {unknown}; known fields: {sorted(known)}")
    return dict(values)


PRESETS: dict[str, dict[str, Any]] = {
    "groot-n1.5": {},
    # Same classes at CPU size: 4 blocks, 4 heads x 16, widths 64, 4 future tokens, 1 VL layer;
    # trained from scratch on CPU, so fan-in init and no dropout (dropout 0.2 measured to cost
    # 40 % of the step rate and to slow an under-fitting model further).
    "tiny": {
        "embodiment_init_std": None,
        "dropout": 0.0,
        "vl_dropout": 0.0,
        "hidden_size": 64,
        "input_embedding_dim": 64,
        "backbone_embedding_dim": 64,
        "num_layers": 4,
        "num_attention_heads": 4,
        "attention_head_dim": 16,
        "num_target_vision_tokens": 4,
        "max_seq_len": 64,
        "vl_num_layers": 1,
        "vl_num_attention_heads": 4,
        "vl_attention_head_dim": 16,
    },
}
