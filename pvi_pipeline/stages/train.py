"""`pvi-pipeline train`: train an action head or an injection method from feature caches.

    pvi-pipeline train --cache caches/demo --method base --out runs/base --steps 2000
    pvi-pipeline train --cache caches/demo --method pvi --init runs/base --aux vjepa2 --out runs/pvi
    pvi-pipeline train ... --out runs/pvi --resume             # continue from the last checkpoint
    pvi-pipeline train ... --log tensorboard                   # + TensorBoard event files in runs/NAME/tb/
    pvi-pipeline train ... --method pvi --aux-positions --out runs/pvi-pos   # position-aware projector
    pvi-pipeline train --cache caches/demo --method base --env-state --out runs/lowdim   # + object poses
    torchrun --nproc-per-node 2 -m pvi_pipeline train ...      # data parallel (gloo CPU / NCCL GPU)

Writes `runs/NAME/` (config.json, checkpoints/<step>/, metrics.jsonl, loss.png, tb/ with --log
tensorboard). An existing run folder is refused unless `--resume` (continues exactly where the
last complete checkpoint left off; on a finished run it says so and exits 0) or `--overwrite`
(starts over). SIGTERM / SIGUSR1 / Ctrl-C save a checkpoint and exit with code 75 (pre-empted:
re-run with --resume), so `train && eval` never goes on with a partial model. A non-finite loss
stops with exit code 2 and `failed.json` in the run folder.
"""

from __future__ import annotations

from pathlib import Path

import typer

from pvi_pipeline.schemas.run import MAX_BATCH_SIZE

_INPUTS = "Inputs"
_METHOD = "Method"
_SCHEDULE = "Schedule"
_ABLATIONS = "Ablations"
_LOW_DIM = "Low-dim / vision estimator"
_RUNTIME = "Runtime"


def command(
    cache: list[Path] = typer.Option(
        ..., "--cache", help="Feature cache store (repeat for a multi-task mixture).", rich_help_panel=_INPUTS
    ),
    out: Path = typer.Option(..., help="Run directory to write (runs/NAME).", rich_help_panel=_INPUTS),
    task_weights: list[float] = typer.Option(
        None,
        "--task-weights",
        help="Sampling weight per --cache, in the same order (repeatable).",
        rich_help_panel=_INPUTS,
    ),
    focus_frames: str = typer.Option(
        None,
        "--focus-frames",
        metavar="START:END",
        help="Draw the samples anchored at frames START..END-1 of every episode more often (where a "
        "task's decision is made). Default: every sample equally often.",
        rich_help_panel=_INPUTS,
    ),
    focus_repeat: int = typer.Option(
        4,
        "--focus-repeat",
        help="With --focus-frames: draw those samples this many times as often.",
        rich_help_panel=_INPUTS,
    ),
    method: str = typer.Option(
        ...,
        help="base | none | pvi | concat | controlnet | referencenet | controlvla.",
        rich_help_panel=_METHOD,
    ),
    init: str = typer.Option(
        None,
        help="Base to fine-tune: a base run dir or one of its checkpoints, or N1.5 action-head weights "
        "(a GR00T checkpoint folder, or a .safetensors with action_head.* keys; the head's size comes "
        "from the config.json beside it, else it is the full-size groot-n1.5 head).",
        rich_help_panel=_METHOD,
    ),
    aux: list[str] = typer.Option(
        None,
        "--aux",
        help="Cached encoder feature for the injection method, e.g. vjepa2 (repeatable; default all).",
        rich_help_panel=_METHOD,
    ),
    preset: str = typer.Option(
        "tiny",
        help="Action-head size of a base run: tiny (CPU) or groot-n1.5 (paper). Fine-tunes take it "
        "from --init.",
        rich_help_panel=_METHOD,
    ),
    dropout: float = typer.Option(
        None, help="Override the preset's dropout (N1.5: 0.2).", rich_help_panel=_METHOD
    ),
    steps: int = typer.Option(2000, help="Optimizer steps (paper: 20000).", rich_help_panel=_SCHEDULE),
    batch_size: int = typer.Option(
        32,
        help=f"Global batch size, split over data-parallel ranks; at most the committed samples "
        f"and {MAX_BATCH_SIZE}.",
        rich_help_panel=_SCHEDULE,
    ),
    lr: float = typer.Option(
        1e-4, help="Peak learning rate (linear warmup 5%, then cosine).", rich_help_panel=_SCHEDULE
    ),
    checkpoint_every: int = typer.Option(
        1000, help="Checkpoint every N steps (and at the end).", rich_help_panel=_SCHEDULE
    ),
    log_every: int = typer.Option(10, help="metrics.jsonl line every N steps.", rich_help_panel=_SCHEDULE),
    log: str = typer.Option(
        "jsonl",
        "--log",
        help="jsonl: metrics.jsonl + loss.png; tensorboard: also event files in OUT/tb/ (needs "
        "pip install 'pvi-pipeline[tensorboard]').",
        rich_help_panel=_SCHEDULE,
    ),
    seed: int = typer.Option(
        42, help="Seed for init, data order, noise and dropout.", rich_help_panel=_SCHEDULE
    ),
    no_zero_init: bool = typer.Option(
        False, "--no-zero-init", help="Random-init projector/injectors.", rich_help_panel=_ABLATIONS
    ),
    freeze_projector: bool = typer.Option(
        False, "--freeze-projector", help="Freeze the aux projector.", rich_help_panel=_ABLATIONS
    ),
    aux_positions: bool = typer.Option(
        None,
        "--aux-positions/--plain-projector",
        help="Learned view, time-step and patch row/column embeddings added to each aux encoder's "
        "tokens before the projector (default for the methods with one); --plain-projector: the "
        "paper's projector.",
        rich_help_panel=_ABLATIONS,
    ),
    env_state: bool = typer.Option(
        False,
        "--env-state",
        help="Low-dim mode: also condition on the cache's observation.environment_state (object poses).",
        rich_help_panel=_LOW_DIM,
    ),
    estimate_env_state: bool = typer.Option(
        False,
        "--estimate-env-state",
        help="Base runs: predict observation.environment_state from the VL tokens and feed the "
        "prediction with the robot state (trained against the cached value; eval needs only cameras).",
        rich_help_panel=_LOW_DIM,
    ),
    env_estimator: str = typer.Option(
        "attention",
        "--env-estimator",
        help="With --estimate-env-state, how the estimator reads the VL tokens: attention (a learned "
        "query pools them) or flat (a linear map of every slot, needs --vl-positions).",
        rich_help_panel=_LOW_DIM,
    ),
    vl_positions: bool = typer.Option(
        False,
        "--vl-positions",
        help="Base runs: learned position embeddings on the VL tokens (which camera and patch each is).",
        rich_help_panel=_LOW_DIM,
    ),
    device: str = typer.Option("cpu", help="Torch device: cpu, cuda or cuda:N.", rich_help_panel=_RUNTIME),
    threads: int = typer.Option(
        None,
        "--threads",
        help="Torch CPU threads (default $OMP_NUM_THREADS, else cores // local ranks); recorded, and "
        "--resume reuses it (another count changes the low bits).",
        rich_help_panel=_RUNTIME,
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue the run in --out from its last checkpoint.",
        rich_help_panel=_RUNTIME,
    ),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="Delete --out and start again.", rich_help_panel=_RUNTIME
    ),
    accept_cache_change: bool = typer.Option(
        False,
        "--accept-cache-change",
        help="With --resume: go on although the cache's committed samples changed since the run "
        "started (e.g. extract committed more episodes).",
        rich_help_panel=_RUNTIME,
    ),
) -> None:
    """Train from the feature cache; checkpoints are atomic and --resume is exact."""
    from pydantic import ValidationError

    from pvi_pipeline.encoders.names import feature_name
    from pvi_pipeline.errors import Preempted, options_error
    from pvi_pipeline.schemas.run import TrainConfig, parse_frame_range, resolve_aux_positions
    from pvi_pipeline.training.session import train

    try:
        cfg = TrainConfig(
            caches=[str(c) for c in cache],
            method=method,
            out=str(out),
            preset=preset,
            init=init,
            aux=[feature_name(a, "--aux") for a in aux or []],
            steps=steps,
            batch_size=batch_size,
            lr=lr,
            checkpoint_every=checkpoint_every,
            log_every=log_every,
            log=log,
            seed=seed,
            task_weights=list(task_weights) if task_weights else None,
            env_state=env_state,
            zero_init=not no_zero_init,
            freeze_projector=freeze_projector,
            aux_positions=resolve_aux_positions(method, aux_positions),
            estimate_env_state=estimate_env_state,
            env_estimator=env_estimator,
            vl_positions=vl_positions,
            focus_frames=parse_frame_range(focus_frames) if focus_frames else None,
            focus_repeat=focus_repeat,
            dropout=dropout,
            torch_threads=threads,
        )
    except ValidationError as err:
        raise options_error("train", err) from None
    if cfg.log == "tensorboard":
        from pvi_pipeline.training.metrics import check_tensorboard

        check_tensorboard()
    result = train(
        cfg, resume=resume, overwrite=overwrite, device=device, accept_cache_change=accept_cache_change
    )
    import os

    if int(os.environ.get("RANK", "0")) == 0:
        if result.already_complete:
            typer.echo(
                f"{out}: already complete at step {result.step}/{cfg.steps} "
                f"(checkpoint {result.checkpoint.path.name}); nothing to do"
            )
            return
        state = "pre-empted, checkpoint saved" if result.preempted else "done"
        loss = f"{result.last_loss:.4f}" if result.last_loss is not None else "-"
        typer.echo(
            f"{out}: {state} at step {result.step}/{cfg.steps}; last loss {loss}; "
            f"{result.steps_per_s:.2f} steps/s; data wait {100 * result.data_wait_share:.1f}%"
        )
    if result.preempted:  # every rank: a partial model must not read as a finished one
        by = _SIGNAL_NAMES.get(result.stop_signal or "", "a pre-emption signal")
        raise Preempted(
            f"{out}: stopped at step {result.step}/{cfg.steps} by {by}; the checkpoint is saved; run the "
            "same command with --resume to continue"
        )


_SIGNAL_NAMES = {"SIGINT": "Ctrl-C (SIGINT)", "SIGTERM": "SIGTERM", "SIGUSR1": "SIGUSR1"}
