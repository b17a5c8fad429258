"""Training-run records: the resolved `train` config and what a run directory's `config.json` holds.

Defaults follow the paper and GR00T N1.5's fine-tune recipe, each with its source:
- lr 1e-4, batch 32: PVI paper, "Implementation details" ("we follow the GR00T recommended
  fine-tuning schedules, using learning rate 1e-4 and batch size 32"); the paper trains 20k steps
  for standard tasks; the default here is 2000 steps, a length a CPU run can afford.
- AdamW betas (0.95, 0.999), cosine schedule, bf16: GR00T N1.5 `scripts/gr00t_finetune.py` ->
  HF `TrainingArguments` (docs/reference/lerobot_format.md §6.2).
- weight_decay 1e-5, warmup_ratio 0.05, save every 1000 steps, seed 42: the same script's defaults
  (lerobot_format.md §6.2 table).
- eps 1e-8 and max_grad_norm 1.0: HF `TrainingArguments` defaults, which the GR00T script does not
  override.
- dropout 0.2 in the DiT and VL self-attention: N1.5 `diffusion_model_cfg` / `vl_self_attention_cfg`
  (docs/reference/groot_n15_action_head.md §0.3); `None` here keeps the preset's value.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pvi_pipeline.errors import UserError

RUN_SCHEMA_VERSION = 1
# The largest global batch `train` accepts (also never more than the committed samples): a
# bound well above any recipe (paper: 32) that stops a typo from exhausting memory.
MAX_BATCH_SIZE = 4096

Method = Literal["base", "none", "pvi", "concat", "controlnet", "referencenet", "controlvla"]
# Methods that consume auxiliary encoder tokens (the rest must not be given --aux).
AUX_METHODS = ("pvi", "concat", "controlnet", "referencenet", "controlvla")


def resolve_aux_positions(method: str, aux_positions: bool | None) -> bool:
    """`train`'s default when unset: position-aware for the methods with an aux projector
    (measured on cued_pick, docs/results.md §4)."""
    return method in AUX_METHODS if aux_positions is None else aux_positions


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


def parse_frame_range(text: str) -> tuple[int, int]:
    """ "84:112" -> (84, 112) (the --focus-frames START:END option)."""
    try:
        start, end = (int(v) for v in text.split(":"))
    except ValueError:
        raise UserError(f"--focus-frames {text!r}: expected START:END frame numbers, e.g. 84:112") from None
    return start, end


class TrainConfig(_Strict):
    """Everything `pvi-pipeline train` needs; written to `runs/NAME/config.json` under `train`."""

    caches: list[str] = Field(min_length=1, description="Feature-cache stores to train from (extract --out).")
    method: Method = Field(
        description="base (head from scratch), none (baseline fine-tune) or an injection method."
    )
    out: str = Field(description="Run directory to create (or resume).")
    preset: Literal["tiny", "groot-n1.5"] = Field("tiny", description="Action-head size preset.")
    init: str | None = Field(
        None,
        description="Base to fine-tune: a base run dir, one of its checkpoints, or an N1.5 action-head .safetensors.",
    )
    aux: list[str] = Field(
        default_factory=list,
        description="Cached encoder(s) fed to the injection method; empty = all in the cache.",
    )
    steps: int = Field(2000, ge=1, description="Optimizer steps (paper: 20000 for standard tasks).")
    batch_size: int = Field(32, ge=1, description="Global batch size, split evenly over data-parallel ranks.")
    lr: float = Field(1e-4, gt=0, description="Peak learning rate (after linear warmup, then cosine to 0).")
    weight_decay: float = Field(1e-5, ge=0, description="AdamW weight decay (GR00T fine-tune default).")
    warmup_ratio: float = Field(0.05, ge=0, lt=1, description="Share of steps with linear LR warmup.")
    betas: tuple[float, float] = Field((0.95, 0.999), description="AdamW betas (GR00T fine-tune).")
    eps: float = Field(1e-8, gt=0, description="AdamW epsilon (HF TrainingArguments default).")
    max_grad_norm: float = Field(
        1.0, gt=0, description="Gradient clipping norm (HF TrainingArguments default)."
    )
    checkpoint_every: int = Field(1000, ge=1, description="Save a checkpoint every N steps (and at the end).")
    log_every: int = Field(10, ge=1, description="Write a metrics.jsonl line every N steps.")
    log: Literal["jsonl", "tensorboard"] = Field(
        "jsonl",
        description="Where training scalars go: metrics.jsonl always; `tensorboard` also writes event "
        "files under RUN/tb/ (pip install 'pvi-pipeline[tensorboard]').",
    )
    seed: int = Field(42, description="Seed for init, data order, noise and dropout.")
    task_weights: list[float] | None = Field(
        None, description="Sampling weight per cache (mixture); default: proportional to size."
    )
    env_state: bool = Field(
        False,
        description="Low-dim mode: also condition on the cache's observation.environment_state (object "
        "poses), fed with the robot state. A fine-tune inherits it from its base run.",
    )
    zero_init: bool = Field(True, description="Zero-init the projector and injectors (ablation: False).")
    freeze_projector: bool = Field(False, description="Freeze the aux projector (ablation: True).")
    aux_positions: bool = Field(
        False,
        description="Position-aware injection: learned view / time-step / patch-row / patch-column "
        "embeddings added to each aux encoder's tokens before the (zero-init) projector, so the "
        "branch can tell where a token came from; off = the paper's plain projector. Only for "
        "methods with an aux projector. The `train` command turns it on for them unless "
        "--plain-projector; the schema default stays off, so records written before the field "
        "existed read as the plain projector they were trained with.",
    )
    estimate_env_state: bool = Field(
        False,
        description="A base run's head estimates the cache's observation.environment_state from its VL "
        "tokens and feeds the estimate with the robot state; the estimate is trained against the "
        "cached value, so the policy needs no environment state at inference (vision only). A "
        "fine-tune inherits its base's head.",
    )
    env_estimator: Literal["attention", "flat"] = Field(
        "attention",
        description="With estimate_env_state, the estimator's readout of the VL tokens: 'attention' "
        "(a learned query pools them, then an MLP) or 'flat' (one linear map of every token slot, "
        "as the linear probe reads them; needs vl_positions).",
    )
    vl_positions: bool = Field(
        False,
        description="A base run's head adds learned position embeddings to the VL tokens (one per "
        "token of the cache's VLM sequence), so its cross-attention can tell which camera and patch "
        "a token came from. A fine-tune inherits its base's head.",
    )
    focus_frames: tuple[int, int] | None = Field(
        None,
        description="Oversample the samples anchored at frames [start, end) of every episode "
        "(e.g. where a memory task's decision is made), `focus_repeat` times as often; "
        "default: every sample equally often.",
    )
    focus_repeat: int = Field(
        4, ge=1, description="How many times as often --focus-frames samples are drawn."
    )
    dropout: float | None = Field(None, ge=0, lt=1, description="Override the preset's dropout (N1.5: 0.2).")
    mixed_precision: Literal["auto", "bf16", "no"] = Field(
        "auto", description="auto: bf16 autocast on CUDA, full fp32 on CPU."
    )
    torch_threads: int | None = Field(
        None,
        ge=1,
        description="CPU threads for torch ops; default $OMP_NUM_THREADS, else cores // local ranks. "
        "Recorded in the run: a resume applies the same count (CPU kernels sum in an order that "
        "depends on it, so another count changes the low bits).",
    )

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.method == "base" and self.init is not None:
            raise ValueError("method 'base' trains the head from scratch: drop --init")
        if self.method != "base" and self.init is None:
            raise ValueError(f"method '{self.method}' fine-tunes a base: pass --init RUN_OR_CHECKPOINT")
        if self.method not in AUX_METHODS and self.aux:
            raise ValueError(
                f"method '{self.method}' takes no auxiliary features: drop --aux {' '.join(self.aux)}"
            )
        for flag, on in (
            ("--estimate-env-state", self.estimate_env_state),
            ("--vl-positions", self.vl_positions),
        ):
            if on and self.method != "base":
                raise ValueError(
                    f"{flag} shapes a base run's head; a fine-tune takes its head from --init "
                    f"(train the base with {flag})"
                )
        if self.estimate_env_state and self.env_state:
            raise ValueError(
                "--estimate-env-state predicts the environment state the policy would otherwise read; "
                "--env-state feeds the true one: pick one"
            )
        if self.env_estimator == "flat" and not (self.estimate_env_state and self.vl_positions):
            raise ValueError(
                "--env-estimator flat reads the tokens by position: it needs --estimate-env-state and --vl-positions"
            )
        if self.focus_frames is not None and not 0 <= self.focus_frames[0] < self.focus_frames[1]:
            raise ValueError(f"--focus-frames {self.focus_frames}: need 0 <= start < end")
        if self.aux_positions and self.method not in AUX_METHODS:
            raise ValueError(
                f"--aux-positions adds a position code in front of the aux projector; method "
                f"'{self.method}' has none (use it with {', '.join(AUX_METHODS)})"
            )
        if self.task_weights is not None and len(self.task_weights) != len(self.caches):
            raise ValueError(
                f"--task-weights has {len(self.task_weights)} values for {len(self.caches)} caches: give one per --cache"
            )
        return self


class CacheRef(_Strict):
    path: str
    fingerprint: str
    # The committed sample set trained on: a cache still being extracted grows, and a resume on
    # a grown set would silently train on other data (None: a record from before this was kept).
    samples: int | None = None
    units: int | None = None
    sample_set: str | None = None  # sha256 over the sorted (unit, samples) of the committed units


class BaseRef(_Strict):
    """What a fine-tune applies its trainable weights to."""

    kind: Literal["scratch", "run", "groot"]
    path: str | None = None  # base run dir (kind run) or N1.5 safetensors (kind groot)
    checkpoint_step: int | None = None  # which checkpoint of the base run
    identity: str | None = None  # content hash of the base head weights
    fingerprints: list[str] = []  # the base run's cache fingerprints
    vlm_identity: str | None = None  # the VLM whose embeddings the base head was trained on


class RunRecord(_Strict):
    """`runs/NAME/config.json`: the resolved config plus everything `load_run` needs."""

    schema_version: int = RUN_SCHEMA_VERSION
    train: TrainConfig
    head: dict  # ActionHeadConfig fields, resolved (architecture is taken from here on load)
    aux: list[str]  # resolved aux encoder names
    aux_dims: dict[str, int]
    # --aux-positions: the token grid [views, time slots, patch rows, patch cols] of each aux
    # encoder's cached tokens (their order in the cache); empty without it.
    aux_grids: dict[str, list[int]] = Field(default_factory=dict)
    caches: list[CacheRef]
    base: BaseRef
    vlm: dict  # VLM spec of the cache
    encoders: dict[str, dict]  # encoder specs used for aux, from the cache
    # quantized storage (extract --storage) of the features the policy reads, by feature name
    # (aux names, vl_embs); eval passes its online features through the same quantization.
    # Empty: plain storage (every run from before quantized storage).
    storage: dict[str, str] = Field(default_factory=dict)
    window: dict  # window spec of the cache
    stats: (
        dict  # {"state": {...}, "action": {...}} (+ "environment_state" in low-dim mode) of the (first) cache
    )
    world_size: int = 1
    torch_threads: int | None = None  # resolved CPU thread count (None: a record from before it was kept)
