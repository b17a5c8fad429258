"""`pvi-pipeline train`: train an action head or an injection method from feature caches.

    pvi-pipeline train --cache caches/demo --method base --out runs/base --steps 2000
    pvi-pipeline train --cache caches/demo --method pvi --init runs/base --aux vjepa2 --out runs/pvi
    pvi-pipeline train ... --out runs/pvi --resume             # continue from the last checkpoint
    pvi-pipeline train ... --log tensorboard                   # + TensorBoard event files in runs/NAME/tb/
    pvi-pipeline train ... --method pvi --aux-positions --out runs/pvi-pos   # position-aware projector
    pvi-pipeline train --cache caches/demo --method base --env-state --out runs/lowdim   # + object poses
    torchrun --nproc-per-node 2 -m pvi_pipeline train ...      # data parallel (gloo CPU / NCCL GPU)

Writes `runs/NAME/` (config.json, checkpoints/<step>/, metrics.jsonl, loss.png, tb/ with --log
tensorboard). Re-running with
`--resume` continues exactly where the last complete checkpoint left off (on a finished run it
says so and exits 0); SIGTERM / SIGUSR1 save a checkpoint and exit with code 75 (pre-empted:
re-run with --resume), so `train && eval` never goes on with a partial model.
"""

from __future__ import annotations

from pathlib import Path

import typer


def command(
    cache: list[Path] = typer.Option(
        ..., "--cache", help="Feature cache store (repeat for a multi-task mixture)."
    ),
    method: str = typer.Option(
        ..., help="base | none | pvi | concat | controlnet | referencenet | controlvla."
    ),
    out: Path = typer.Option(..., help="Run directory to write (runs/NAME)."),
    preset: str = typer.Option(
        "tiny",
        help="Action-head size of a base run: tiny (CPU) or groot-n1.5 (paper). Fine-tunes take the "
        "architecture from --init.",
    ),
    init: str = typer.Option(
        None,
        help="Base to fine-tune: a base run dir, one of its checkpoints, or N1.5 action-head weights: "
        "a GR00T checkpoint folder (config.json + *.safetensors, sharded ok) or a .safetensors file "
        "with keys action_head.* (backbone.* ignored). The head's dimensions come from the "
        "action_head_cfg of the config.json in that folder / beside that file (so reduced-size heads "
        "work); a lone .safetensors is read as the full-size groot-n1.5 head.",
    ),
    aux: list[str] = typer.Option(
        None, "--aux", help="Cached encoder feature for the injection method (repeatable; default all)."
    ),
    steps: int = typer.Option(20_000, help="Optimizer steps (paper: 20k)."),
    batch_size: int = typer.Option(32, help="Global batch size, split over data-parallel ranks."),
    lr: float = typer.Option(1e-4, help="Peak learning rate (linear warmup 5%, then cosine)."),
    checkpoint_every: int = typer.Option(1000, help="Checkpoint every N steps (and at the end)."),
    log_every: int = typer.Option(10, help="metrics.jsonl line every N steps."),
    log: str = typer.Option(
        "jsonl",
        "--log",
        help="jsonl: metrics.jsonl + loss.png; tensorboard: also TensorBoard event files in OUT/tb/ "
        "(the same scalars; needs pip install 'pvi-pipeline[tensorboard]').",
    ),
    seed: int = typer.Option(42, help="Seed for init, data order, noise and dropout."),
    task_weights: list[float] = typer.Option(
        None, "--task-weights", help="Sampling weight per --cache, in the same order (repeatable)."
    ),
    env_state: bool = typer.Option(
        False,
        "--env-state",
        help="low-dim mode: also condition on the cache's observation.environment_state (object poses)",
    ),
    no_zero_init: bool = typer.Option(
        False, "--no-zero-init", help="Ablation: random-init projector/injectors."
    ),
    freeze_projector: bool = typer.Option(
        False, "--freeze-projector", help="Ablation: freeze the aux projector."
    ),
    aux_positions: bool = typer.Option(
        None,
        "--aux-positions/--plain-projector",
        help="Position-aware injection, the default for the fine-tunes with an aux projector (pvi, "
        "concat, controlnet, referencenet, controlvla): learned view, time-step and patch "
        "row/column embeddings are added to each aux encoder's tokens before the projector, so the "
        "branch knows where each token came from (the DiT's cross-attention and V-JEPA2's RoPE "
        "tokens carry no position otherwise). (V+T+H+W) x d_E parameters per encoder; the step-0 "
        "output still equals the base. --plain-projector: the paper's projector. Measured on "
        "cued_pick: the position-aware branch chose the cued side in 82 % of 50 rollouts, the "
        "plain one in 44 % (docs/results.md §4).",
    ),
    estimate_env_state: bool = typer.Option(
        False,
        "--estimate-env-state",
        help="Base runs: the head predicts the cache's observation.environment_state (object poses) "
        "from its VL tokens and feeds the prediction with the robot state, trained against the "
        "cached value (MSE added to the loss). Eval then needs only the cameras: a vision-only "
        "policy with privileged supervision in training. Measured on press_button: "
        "docs/results.md §2.",
    ),
    env_estimator: str = typer.Option(
        "attention",
        "--env-estimator",
        help="With --estimate-env-state: how the estimator reads the VL tokens. attention: a learned "
        "query pools them, then an MLP. flat: one linear map of every token slot (the linear probe's "
        "readout; needs --vl-positions). Measured on transfer_cube: docs/results.md §2.",
    ),
    vl_positions: bool = typer.Option(
        False,
        "--vl-positions",
        help="Base runs: add learned position embeddings to the VL tokens, so the head's "
        "cross-attention knows which camera and patch each token came from (N1.5's VLM tokens "
        "carry that themselves; the tiny random VLM's barely do). Measured on press_button, "
        "vision only: see docs/results.md §2.",
    ),
    focus_frames: str = typer.Option(
        None,
        "--focus-frames",
        metavar="START:END",
        help="Oversample the samples anchored at frames START..END-1 of every episode, where a "
        "short part decides the rest (cued_pick: the arms start and choose a side at step 100, "
        "so 84:112). Default: every sample equally often.",
    ),
    focus_repeat: int = typer.Option(
        4, "--focus-repeat", help="With --focus-frames: draw those samples this many times as often."
    ),
    dropout: float = typer.Option(None, help="Override the preset's dropout (N1.5: 0.2)."),
    device: str = typer.Option(None, help="cpu | cuda (default: cuda if available)."),
    threads: int = typer.Option(
        None,
        "--threads",
        help="Torch CPU threads (default $OMP_NUM_THREADS, else cores // local ranks). Recorded in the "
        "run; --resume reuses it, since another count changes the low bits of CPU results.",
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run in --out from its last checkpoint."
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete --out and start again."),
) -> None:
    """Train from the feature cache; checkpoints are atomic and --resume is exact."""
    from pydantic import ValidationError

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
            aux=list(aux or []),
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
    result = train(cfg, resume=resume, overwrite=overwrite, device=device)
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
        raise Preempted(
            f"{out}: stopped at step {result.step}/{cfg.steps} on a pre-emption signal; the checkpoint "
            f"is saved; run the same command with --resume to continue"
        )
