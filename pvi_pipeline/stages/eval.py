"""`pvi-pipeline eval`: closed-loop rollouts of a trained run (or a sanity policy) in MuJoCo.

    pvi-pipeline eval --run runs/pvi --task transfer_cube,insertion --episodes 50 --seed 0 --out evals/pvi
    pvi-pipeline eval --policy expert --task transfer_cube --episodes 10 --out evals/expert --workers 2
    pvi-pipeline eval --policy jitter --task press_button --episodes 100 --out evals/jitter
    pvi-pipeline eval --run runs/pvi --task transfer_cube --out evals/pvi --scheduler tcp://10.0.0.1:8786
    pvi-pipeline eval --server ws://127.0.0.1:8765 --task transfer_cube --out evals/pvi  # `pvi-pipeline serve`

Writes OUT/eval_config.json, OUT/rollouts.parquet (task, seed, success, steps, time_s, ... one row
per rollout), OUT/eval_info.json (LeRobot's layout) and OUT/videos/<group>_<task>/eval_episode_<i>.mp4.
Re-running the same command resumes: finished rollouts are skipped, and only while the run's
weights are the recorded ones (eval_config.json: checkpoint step + weights hash; --overwrite
starts over). One eval writes a folder at a time. With --server the rollouts run
here and the policy on the server (same actions as in-process; the run is the one it serves).
"""

from __future__ import annotations

from pathlib import Path

import typer

from pvi_pipeline.errors import UserError, options_error


def _image_size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--image-size {text!r}: expected HxW, e.g. 240x320") from None
    return h, w


def command(
    out: Path = typer.Option(
        ..., "--out", help="Output folder (created; re-run the same command to resume)."
    ),
    task: list[str] = typer.Option(
        ...,
        "--task",
        help="Sim task name; repeat or comma-separate for several, or 'all' (`pvi-pipeline tasks`).",
    ),
    run: Path = typer.Option(None, "--run", help="Trained run directory (`pvi-pipeline train --out`)."),
    policy: str = typer.Option(
        None, "--policy", help="Sanity policy instead of --run: expert, zero, random or jitter."
    ),
    episodes: int = typer.Option(10, "--episodes", help="Rollouts per task."),
    seed: int = typer.Option(
        0, "--seed", help="Eval seed; rollout seeds start at 2**30 + seed (never a demo seed)."
    ),
    workers: int = typer.Option(1, "--workers", help="Local worker processes."),
    scheduler: str = typer.Option(None, "--scheduler", help="Dask scheduler address (tcp://HOST:PORT)."),
    max_steps: int = typer.Option(
        None, "--max-steps", help="Cap on env steps per rollout (default: the task's)."
    ),
    action_steps: int = typer.Option(
        None,
        "--action-steps",
        help="Actions executed per predicted chunk (default: 4 with temporal ensembling, else 8).",
    ),
    sample_steps: int = typer.Option(4, "--sample-steps", help="Euler steps of the flow-matching sampler."),
    temporal_ensemble: str = typer.Option(
        None,
        "--temporal-ensemble",
        metavar="M|off",
        help="ACT temporal ensembling with weight decay m: each executed action averages every "
        "overlapping chunk's prediction. Default for a run evaluated in-process: 0.01 with 4 "
        "actions per chunk, which lifted every trained policy it was measured on (press_button "
        "low-dim 43 -> 48/50, transfer_cube 35 -> 44/50, cued_pick 1 -> 19/50; docs/results.md). "
        "'off' executes chunks as predicted (8 steps), as sanity policies and --server always do.",
    ),
    videos: int = typer.Option(2, "--videos", help="Record mp4s of the first N rollouts of each task."),
    image_size: str = typer.Option(
        None, "--image-size", help="Camera HxW (default: the training dataset's)."
    ),
    device: str = typer.Option("cpu", "--device", help="Torch device of the policy."),
    server: str = typer.Option(
        None, "--server", help="Policy server URL (ws://HOST:PORT of `pvi-pipeline serve`) instead of --run."
    ),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Delete --out's earlier rollouts and start over (e.g. after the run trained on).",
    ),
) -> None:
    """Evaluate a run (or the expert / zero / random / jitter sanity policy) in closed loop."""
    from pydantic import ValidationError

    from pvi_pipeline.evaluation.config import EvalConfig, resolve_execution
    from pvi_pipeline.evaluation.runner import run_eval
    from pvi_pipeline.stages.demos import resolve_tasks

    if server and not policy and not run:  # the run the server serves (its folder as the server sees it)
        from pvi_pipeline.serve.client import fetch_metadata

        run = Path(fetch_metadata(server)["run_dir"])
    action_steps, temporal_ensemble = resolve_execution(
        ensembles=not policy and not server, action_steps=action_steps, temporal_ensemble=temporal_ensemble
    )
    try:
        cfg = EvalConfig(
            out=str(out),
            tasks=resolve_tasks(task),
            run=str(run) if run else None,
            policy=policy or "run",
            episodes=episodes,
            seed=seed,
            workers=workers,
            scheduler=scheduler,
            max_steps=max_steps,
            action_steps=action_steps,
            sample_steps=sample_steps,
            temporal_ensemble=temporal_ensemble,
            videos=videos,
            image_size=_image_size(image_size),
            device=device,
            server=server,
        )
    except ValidationError as err:
        raise options_error("eval", err) from None
    result = run_eval(cfg, overwrite=overwrite)
    for t in result.eval_info["per_task"]:
        m = t["metrics"]
        lo, hi = m["pc_success_ci95"]
        label = result.eval_info["labels"][t["task_id"]]
        typer.echo(
            f"{label}: {m['pc_success']:.1f}% [{lo:.0f}-{hi:.0f}] ({m['n_success']}/{m['n_episodes']})"
        )
        for key, r in m["outcome_rates"].items():
            typer.echo(
                f"  {key}: {r['pc']:.1f}% [{r['ci95'][0]:.0f}-{r['ci95'][1]:.0f}] ({r['n']}/{r['of']})"
            )
    typer.echo(f"overall: {result.eval_info['overall']['pc_success']:.1f}% -> {result.out}")
