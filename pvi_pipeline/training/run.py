"""Run directories and `load_run`: a trained policy back from `runs/NAME/`, ready for evaluation.

runs/NAME/
  config.json                       RunRecord: resolved TrainConfig, head config, base reference,
                                    cache fingerprints, VLM / encoder / window specs, stats
  checkpoints/<step>/model.safetensors   trainable weights (base: the whole head); metadata
                                    names the method, step and the base identity they apply to
  checkpoints/<step>/training_state.safetensors   optimizer, scheduler, RNG states, loader
                                    position (tensors + a JSON tree: no pickle)
  checkpoints/<step>/checksums.json sha256 of both files, checked whenever they are loaded
  checkpoints/last                  the newest complete checkpoint's folder name
  metrics.jsonl, loss.png, tb/      feedback (tb/ only when tensorboard is installed)
  failed.json                       only after a non-finite step stopped training (`status` shows it)

run = load_run("runs/pvi", device="cpu")
actions = run.policy.sample(batch, steps=4)      # [B, horizon, action_dim], normalized
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pvi_pipeline.atomic import write_text_atomic
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.run import RunRecord
from pvi_pipeline.training.checkpoint import Checkpoint, last_checkpoint, require_checkpoint
from pvi_pipeline.training.factory import (
    load_groot_head,
    load_state_strict,
    make_head,
    make_policy,
    record_aux_grids,
    weights_identity,
)

CONFIG_FILE = "config.json"


def read_record(run_dir: str | Path) -> RunRecord:
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise UserError(f"{run_dir}: not a run directory (no {CONFIG_FILE})")
    try:
        return RunRecord.model_validate_json(path.read_text())
    except Exception as err:
        raise UserError(f"{path}: not a valid run record: {err}") from err


def write_record(run_dir: Path, record: RunRecord) -> None:
    write_text_atomic(run_dir / CONFIG_FILE, json.dumps(record.model_dump(mode="json"), indent=2) + "\n")


@dataclass
class LoadedRun:
    """A trained policy with everything evaluation needs to feed it as training did.

    policy:      eval mode; `policy.sample(batch, steps)` -> [B, horizon, action_dim] (normalized)
    config:      the run's config.json as a dict
    stats:       {"state": {...}, "action": {...}} normalization stats of the training cache
                 (+ "environment_state" for a low-dim run, head config env_state_dim > 0)
    fingerprint: fingerprint of the (first) training cache
    window:      window spec dict (frames, sample fps, action horizon)
    encoders:    encoder spec dicts for the aux features the policy consumes, by name
    vlm:         VLM spec dict
    step:        checkpoint step loaded
    checkpoint:  the checkpoint loaded (`.identity()`: step + weights hash)
    """

    policy: torch.nn.Module
    config: dict[str, Any]
    stats: dict
    fingerprint: str
    window: dict
    encoders: dict[str, dict]
    vlm: dict
    step: int
    run_dir: Path
    checkpoint: Checkpoint


def base_head(record: RunRecord, device: torch.device | str = "cpu") -> tuple[torch.nn.Module, str]:
    """The head a fine-tune applies to, with the base weights; checks the base identity."""
    head = make_head(record.head, device)
    base = record.base
    if base.kind == "run":
        base_record = read_record(base.path)
        ckpt = _checkpoint_at(Path(base.path), base.checkpoint_step)
        tensors = ckpt.load_weights(device)
        load_state_strict(head, tensors, ckpt.model_file)
        identity = weights_identity(tensors)
        del base_record
    elif base.kind == "groot":
        identity = weights_identity(load_groot_head(Path(base.path), head))
    else:
        raise UserError(f"run record names base kind {base.kind!r}, which has no base head")
    if base.identity and identity != base.identity:
        raise UserError(
            f"{base.path}: base weights changed since the fine-tune was trained (identity {identity}, "
            f"the run expects {base.identity}); the fine-tune's weights only apply to the original base"
        )
    return head, identity


def _checkpoint_at(run_dir: Path, step: int | None) -> Checkpoint:
    if step is None:
        return require_checkpoint(run_dir)
    from pvi_pipeline.training.checkpoint import step_dirname

    path = run_dir / "checkpoints" / step_dirname(step)
    ckpt = require_checkpoint(path) if path.exists() else None
    if ckpt is None:
        raise UserError(
            f"{run_dir}: checkpoint of step {step} (the one the fine-tune was trained on) is gone"
        )
    return ckpt


def _load_method_weights(policy, trainable, tensors: dict, source: Path, method: str) -> None:
    """Put a fine-tune checkpoint's tensors into `policy`: every trainable tensor must be there, and
    nothing but those and the method's new frozen parts (a frozen projector; runs saved before
    those were stored rebuild them from the method's fixed seed)."""
    required = {n for n, _ in trainable}
    allowed = set(policy.checkpoint_names()) if hasattr(policy, "checkpoint_names") else required
    missing, unexpected = sorted(required - set(tensors)), sorted(set(tensors) - allowed - required)
    if missing or unexpected:
        raise UserError(
            f"{source}: holds {len(tensors)} tensors, method {method} trains {len(required)}; "
            f"missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    params = dict(policy.named_parameters())
    with torch.no_grad():
        for n, value in tensors.items():
            if tuple(value.shape) != tuple(params[n].shape):
                raise UserError(
                    f"{source}: tensor {n} has shape {tuple(value.shape)}, the policy expects {tuple(params[n].shape)}"
                )
            params[n].copy_(value)


def load_run(run_dir: str | Path, device: str | torch.device = "cpu", step: int | None = None) -> LoadedRun:
    """Rebuild the policy of `run_dir` at its last complete checkpoint (or `step`), in eval mode.

    A fine-tune is rebuilt from its base (base run checkpoint or N1.5 safetensors, identity
    checked), wrapped by its method, then given the fine-tune's trainable weights (all of them,
    and no others: the key set is checked).
    """
    run_dir = Path(run_dir)
    record = read_record(run_dir)
    ckpt = (
        _checkpoint_at(run_dir, step)
        if step is not None
        else last_checkpoint(run_dir / "checkpoints", strict=True)
    )
    if ckpt is None:
        raise UserError(f"{run_dir}: no complete checkpoint under checkpoints/ (train it first)")
    train = record.train
    tensors = ckpt.load_weights(device)
    if train.method == "base":
        head = make_head(record.head, device)
        load_state_strict(head, tensors, ckpt.model_file)
        policy = head
    else:
        head, identity = base_head(record, device)
        meta_identity = ckpt.metadata().get("base_identity")
        if meta_identity and meta_identity != identity:
            raise UserError(
                f"{ckpt.model_file}: weights apply to base {meta_identity}, the recorded base is {identity}"
            )
        policy, trainable = make_policy(
            train.method,
            head,
            record.aux_dims,
            train.zero_init,
            train.freeze_projector,
            record_aux_grids(record),  # --aux-positions: the grids the run was trained with
        )
        _load_method_weights(policy, trainable, tensors, ckpt.model_file, train.method)
    policy.to(device).eval()
    policy.requires_grad_(False)
    return LoadedRun(
        policy=policy,
        config=record.model_dump(mode="json"),
        stats=record.stats,
        fingerprint=record.caches[0].fingerprint,
        window=record.window,
        encoders=record.encoders,
        vlm=record.vlm,
        step=ckpt.step,
        run_dir=run_dir,
        checkpoint=ckpt,
    )
