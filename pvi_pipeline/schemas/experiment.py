"""Declarative experiment configs: which demos, caches, trainings and evals a study needs.

An experiment is a list of runs over a shared demo set; every artifact (dataset, cache, base run)
is keyed by the hash of the settings that produce it, so experiments that share settings share
the artifact and nothing is extracted or trained twice.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pvi_pipeline.schemas.run import AUX_METHODS, resolve_aux_positions


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")
    # Fields added after artifacts were keyed: at their default they stay out of the key, so the
    # folders of earlier experiments keep their names.
    later_fields: ClassVar[frozenset[str]] = frozenset()

    def key_settings(self, exclude: frozenset[str] = frozenset()) -> dict:
        settings = self.model_dump(mode="json", exclude=set(exclude))
        for name in self.later_fields - exclude:
            if getattr(self, name) == type(self).model_fields[name].default:
                del settings[name]
        return settings

    def key(self) -> str:
        """Short content hash: the folder name of the artifact these settings produce."""
        blob = json.dumps(self.key_settings(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:10]


class DemosConfig(_Strict):
    tasks: list[str]
    episodes: int = Field(20, ge=1, description="successful expert episodes per task")
    seed: int = 0
    image_size: str = "96x128"


class ExtractConfig(_Strict):
    encoders: list[str] = ["vjepa2-tiny"]
    vlm: str = "vlm-tiny"
    frames: int = 8
    anchor_stride: int = 1


class TrainConfig(_Strict):
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-4
    preset: str = "tiny"
    seed: int = 0
    # Low-dim mode (`train --env-state`): for the base run; its fine-tunes inherit it.
    env_state: bool = False
    # `train --focus-frames START:END --focus-repeat N`: oversample the decisive anchors.
    focus_frames: tuple[int, int] | None = None
    focus_repeat: int = Field(4, ge=1)
    # The base run's head (`train --vl-positions`, `train --estimate-env-state`); fine-tunes
    # inherit it.
    vl_positions: bool = False
    estimate_env_state: bool = False
    env_estimator: Literal["attention", "flat"] = "attention"  # `train --env-estimator`
    later_fields: ClassVar[frozenset[str]] = frozenset(
        {"focus_frames", "focus_repeat", "vl_positions", "estimate_env_state", "env_estimator"}
    )
    head_fields: ClassVar[tuple[str, ...]] = ("vl_positions", "estimate_env_state", "env_estimator")

    @model_validator(mode="after")
    def _flat_estimator_needs_positions(self) -> TrainConfig:
        # Refused here, before any demos are recorded, rather than at the base's train step.
        if self.env_estimator == "flat" and not (self.estimate_env_state and self.vl_positions):
            raise ValueError("env_estimator 'flat' needs estimate_env_state and vl_positions")
        return self


class RunConfig(_Strict):
    """One fine-tune of the base policy with an injection method."""

    name: str
    method: str
    aux: list[str] = []
    zero_init: bool = True
    freeze_projector: bool = False
    # Position-aware injection (`train --aux-positions`). None: train's default, on for the
    # methods with an aux projector; false: the paper's plain projector.
    aux_positions: bool | None = None
    # Overrides of the experiment's extract settings for this run alone (e.g. frames for the
    # `frames` study); a run with overrides gets its own cache (and its own base run).
    extract: dict = {}
    # The fine-tune seed of this run alone (a second seed of a row); None: the experiment's.
    seed: int | None = None

    @model_validator(mode="after")
    def _positions_need_a_projector(self) -> RunConfig:
        if self.aux_positions and self.method not in AUX_METHODS:
            raise ValueError(
                f"run {self.name!r}: aux_positions needs a method with an aux projector "
                f"({', '.join(AUX_METHODS)}), not {self.method!r}"
            )
        return self

    @property
    def positions(self) -> bool:
        """The resolved aux_positions setting this run trains with."""
        return resolve_aux_positions(self.method, self.aux_positions)

    def key_settings(self, exclude: frozenset[str] = frozenset()) -> dict:
        # Keyed by what the run trains with, and off stays out of the key: the runs keyed before
        # the field existed (plain) and after (explicit true) keep their folders.
        settings = super().key_settings(exclude | {"aux_positions"})
        if self.positions:
            settings["aux_positions"] = True
        return settings


class EvalConfig(_Strict):
    tasks: list[str] | None = None  # default: the demo tasks
    episodes: int = Field(10, ge=1)
    seed: int = 100_000
    workers: int = 1
    action_steps: int | None = None  # None: 8 (the studies' setting before `eval` ensembled)
    max_steps: int | None = None  # cap on env steps per rollout (default: the task's own)
    videos: int = 2
    temporal_ensemble: float | None = None  # `eval --temporal-ensemble M`; None: off
    later_fields: ClassVar[frozenset[str]] = frozenset({"temporal_ensemble"})


class ExperimentConfig(_Strict):
    name: str
    description: str = ""
    demos: DemosConfig
    extract: ExtractConfig = ExtractConfig()
    base: TrainConfig = TrainConfig(steps=2000)
    finetune: TrainConfig = TrainConfig()
    runs: list[RunConfig]
    eval: EvalConfig = EvalConfig()
    baseline: str = "none"  # run name the report computes deltas against

    @model_validator(mode="after")
    def _unique_run_names(self) -> ExperimentConfig:
        names = [r.name for r in self.runs]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"run names must be unique, repeated: {sorted(dup)}")
        return self

    @model_validator(mode="after")
    def _head_settings_belong_to_the_base(self) -> ExperimentConfig:
        for name in TrainConfig.head_fields:
            if getattr(self.finetune, name) != TrainConfig.model_fields[name].default:
                raise ValueError(
                    f"finetune.{name}: it shapes the base run's head (set base.{name}); fine-tunes inherit it"
                )
        return self

    def extract_for(self, run: RunConfig) -> ExtractConfig:
        return self.extract.model_copy(update=run.extract) if run.extract else self.extract

    def finetune_for(self, run: RunConfig) -> TrainConfig:
        return self.finetune if run.seed is None else self.finetune.model_copy(update={"seed": run.seed})

    @classmethod
    def load(cls, path: Path) -> ExperimentConfig:
        return cls.model_validate_json(Path(path).read_text())

    def scaled(self, scale: float) -> ExperimentConfig:
        """The same study with demos, training steps and rollouts multiplied by `scale`."""
        if scale == 1.0:
            return self

        def s(n: int) -> int:
            return max(1, round(n * scale))

        return self.model_copy(
            update={
                "demos": self.demos.model_copy(update={"episodes": s(self.demos.episodes)}),
                "base": self.base.model_copy(update={"steps": s(self.base.steps)}),
                "finetune": self.finetune.model_copy(update={"steps": s(self.finetune.steps)}),
                "eval": self.eval.model_copy(update={"episodes": s(self.eval.episodes)}),
            }
        )
