"""EvalConfig: the resolved settings of one eval, saved as `<out>/eval_config.json`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from pvi_pipeline.atomic import write_json_atomic
from pvi_pipeline.errors import UserError

EVAL_CONFIG_FILE = "eval_config.json"

# Executing chunks as predicted (sanity policies, `--temporal-ensemble off`): 8 of the
# 16 actions beat 4 on the same heads (28/30 vs 23/30, 35 vs 27/50; docs/results.md §2-3) and
# halve the policy calls.
DEFAULT_ACTION_STEPS = 8
# A run (in-process or served): ACT's averaging of overlapping chunks, re-planning every 4 steps.
# It lifted every trained policy it was measured on (press_button low-dim 43 -> 48/50,
# transfer_cube 35 -> 44/50, cued_pick 1 -> 19/50; docs/results.md).
ENSEMBLE_ACTION_STEPS = 4
DEFAULT_TEMPORAL_ENSEMBLE = 0.01

# Fields that only change how the work is run, not its results: they may differ on resume.
# `server` too: a served run gives the actions an in-process one gives (tests/test_serve.py).
_EXECUTION_FIELDS = {"workers", "scheduler", "episodes", "progress", "server"}


class EvalConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    out: str = Field(
        description="output folder (eval_config.json, rollouts.parquet, eval_info.json, videos/)"
    )
    tasks: list[str] = Field(min_length=1, description="sim task names (pvi_pipeline.sim.list_tasks())")
    run: str | None = Field(None, description="trained run directory (checkpoint + its base)")
    policy: Literal["run", "expert", "zero", "random", "jitter"] = Field(
        "run", description="'run' evaluates --run; expert/zero/random/jitter are sanity policies"
    )
    episodes: int = Field(10, ge=1, description="rollouts per task")
    seed: int = Field(0, ge=0, description="eval seed; rollout i uses seed EVAL_SEED_BASE + seed + i")
    max_steps: int | None = Field(
        None, ge=1, description="cap on env steps per rollout (default: the task's)"
    )
    action_steps: int = Field(DEFAULT_ACTION_STEPS, ge=1, description="actions executed per predicted chunk")
    sample_steps: int = Field(4, ge=1, description="Euler steps K of the flow-matching sampler")
    temporal_ensemble: float | None = Field(
        None,
        ge=0,
        description="ACT temporal ensembling: average the overlapping chunks' actions with weights "
        "exp(-m * i), oldest first (ACT: m = 0.01 with --action-steps 1); None: execute chunks as predicted",
    )
    image_size: tuple[int, int] | None = Field(
        None, description="(H, W) rendered per camera; default: the training dataset's size, else 240x320"
    )
    videos: int = Field(2, ge=0, description="record mp4s of the first N rollouts of each task")
    workers: int = Field(1, ge=1, description="local worker processes")
    scheduler: str | None = Field(None, description="Dask scheduler address (tcp://host:port)")
    device: str = Field("cpu", description="torch device of the policy")
    server: str | None = Field(
        None, description="policy server URL (ws://HOST:PORT, `pvi-pipeline serve`) serving `run`"
    )
    progress: bool = Field(True, description="show a tqdm progress bar")

    @model_validator(mode="after")
    def _check(self) -> EvalConfig:
        if self.policy == "run" and not self.run:
            raise ValueError("give --run RUN_DIR, or --policy expert|zero|random|jitter for a sanity policy")
        if self.policy != "run" and self.run:
            raise ValueError(f"--run and --policy {self.policy} are exclusive")
        if self.policy != "run" and self.server:
            raise ValueError(f"--server and --policy {self.policy} are exclusive")
        if self.temporal_ensemble is not None and self.policy != "run":
            raise ValueError(
                f"--temporal-ensemble applies to a run evaluated in-process or served, not to --policy {self.policy}"
            )
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks listed twice: {self.tasks}")
        return self

    @property
    def policy_name(self) -> str:
        return Path(self.run).name if self.policy == "run" else self.policy


def resolve_execution(
    *, ensembles: bool, action_steps: int | None, temporal_ensemble: str | None
) -> tuple[int, float | None]:
    """(actions per chunk, ensemble weight decay m or None) from `eval`'s options.

    `ensembles`: the policy is a trained run, in-process or served (sanity policies do not average
    chunks). Unset options take the measured defaults: 4 ensembled steps for a run, else 8 as
    predicted; `eval --server` sends them with every reset, so it executes what in-process eval does.
    `temporal_ensemble` is a decay m (e.g. "0.01") or "off".
    """
    if temporal_ensemble is None:
        m = DEFAULT_TEMPORAL_ENSEMBLE if ensembles else None
    elif temporal_ensemble.strip().lower() == "off":
        m = None
    else:
        try:
            m = float(temporal_ensemble)
        except ValueError:
            raise UserError(
                f"--temporal-ensemble {temporal_ensemble!r}: give a weight decay m >= 0 (ACT: 0.01) or 'off'"
            ) from None
    if action_steps is None:
        action_steps = ENSEMBLE_ACTION_STEPS if m is not None else DEFAULT_ACTION_STEPS
    return action_steps, m


def save_or_check_config(cfg: EvalConfig, extra: dict) -> None:
    """Write `<out>/eval_config.json`, or check that an existing one describes the same eval.

    `extra` holds resolved facts saved beside the config (run method, training tasks, image size).
    A resumed eval must agree on every field that changes results; otherwise it is refused.
    """
    path = Path(cfg.out) / EVAL_CONFIG_FILE
    new = {"config": cfg.model_dump(mode="json"), **extra}
    if path.is_file():
        old = json.loads(path.read_text())
        old_cfg = old.get("config", {})
        diff = sorted(
            k
            for k in set(old_cfg) | set(new["config"])
            if k not in _EXECUTION_FIELDS and old_cfg.get(k) != new["config"].get(k)
        )
        if diff:
            changes = ", ".join(f"{k}: {old_cfg.get(k)!r} -> {new['config'].get(k)!r}" for k in diff)
            hint = "use another --out, or pass --overwrite to discard its rollouts and start over"
            if set(diff) <= {"action_steps", "temporal_ensemble"}:  # e.g. made before the default changed
                te = old_cfg.get("temporal_ensemble")
                hint = (
                    f"to continue it pass --action-steps {old_cfg.get('action_steps')} --temporal-ensemble "
                    f"{'off' if te is None else te}, or use another --out, or pass --overwrite to start over"
                )
            raise UserError(f"{path}: this folder holds a different eval ({changes}); {hint}")
        was, now = old.get("checkpoint"), new.get("checkpoint")
        if was and was != now:  # the run trained on (or was replaced) since these rollouts
            raise UserError(
                f"{path}: its rollouts come from step {was['step']} (weights {was['weights_sha256']}) of "
                f"run {cfg.run}, which now holds step {now and now['step']} (weights "
                f"{now and now['weights_sha256']}); resuming would mix two models. Evaluate the new weights "
                "in another --out, or pass --overwrite to discard these rollouts and start over"
            )
    write_json_atomic(path, new)


def load_eval_config(out_dir: str | Path) -> dict:
    path = Path(out_dir) / EVAL_CONFIG_FILE
    if not path.is_file():
        raise UserError(f"{path}: not an eval folder (no {EVAL_CONFIG_FILE})")
    return json.loads(path.read_text())
