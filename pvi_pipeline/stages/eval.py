"""`pvi-pipeline eval`: closed-loop rollouts of a trained run (or a sanity policy) in MuJoCo.

    pvi-pipeline eval --run runs/pvi --episodes 50 --seed 0 --out evals/pvi   # the run's tasks
    pvi-pipeline eval --run runs/pvi --task transfer_cube,insertion --out evals/pvi
    pvi-pipeline eval --policy expert --task transfer_cube --episodes 10 --out evals/expert --workers 2
    pvi-pipeline eval --policy jitter --task press_button --episodes 100 --out evals/jitter
    pvi-pipeline eval --run runs/pvi --out evals/pvi --scheduler tcp://10.0.0.1:8786
    pvi-pipeline eval --server ws://127.0.0.1:8765 --out evals/pvi  # `pvi-pipeline serve`

Writes OUT/eval_config.json, OUT/rollouts.parquet (task, seed, success, steps, time_s, ... one row
per rollout), OUT/eval_info.json (LeRobot's layout) and OUT/videos/<group>_<task>/eval_episode_<i>.mp4.
Re-running the same command resumes: finished rollouts are skipped, and only while the run's
weights are the recorded ones (eval_config.json: checkpoint step + weights hash; --overwrite
starts over). One eval writes a folder at a time. With --server the rollouts run here and the
policy on the server, with the chunk execution in-process eval uses (each reset asks for it);
a server with a token needs $PVI_SERVE_TOKEN. Rollouts aborted on a non-finite action count as
failures, are reported, and make the command exit 1.
"""

from __future__ import annotations

from pathlib import Path

import typer

from pvi_pipeline.errors import PartialFailure, UserError, check_device, options_error
from pvi_pipeline.paths import check_out_folder

_POLICY = "Policy (one of --run, --server, --policy)"
_ROLLOUTS = "Rollouts"
_CHUNKS = "Chunk execution"
_COMPUTE = "Compute"
_OUTPUT = "Output"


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
        ...,
        "--out",
        help="Output folder (created; re-run the same command to resume).",
        rich_help_panel=_OUTPUT,
    ),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Delete --out's earlier rollouts and start over (e.g. after the run trained on).",
        rich_help_panel=_OUTPUT,
    ),
    run: Path = typer.Option(
        None, "--run", help="Trained run directory (`pvi-pipeline train --out`).", rich_help_panel=_POLICY
    ),
    server: str = typer.Option(
        None,
        "--server",
        help="Policy server URL (ws://HOST:PORT of `pvi-pipeline serve`); evaluates the run it serves.",
        rich_help_panel=_POLICY,
    ),
    policy: str = typer.Option(
        None,
        "--policy",
        help="Sanity policy instead of a run: expert, zero, random or jitter.",
        rich_help_panel=_POLICY,
    ),
    task: list[str] = typer.Option(
        None,
        "--task",
        help="Sim task; repeat or comma-separate for several, or 'all' (`pvi-pipeline tasks`). "
        "Default: the tasks the run was trained on; required with --policy.",
        rich_help_panel=_ROLLOUTS,
    ),
    episodes: int = typer.Option(10, "--episodes", help="Rollouts per task.", rich_help_panel=_ROLLOUTS),
    seed: int = typer.Option(
        0,
        "--seed",
        help="Eval seed; rollout seeds start at 2**30 + seed (never a demo seed).",
        rich_help_panel=_ROLLOUTS,
    ),
    max_steps: int = typer.Option(
        None,
        "--max-steps",
        help="Cap on env steps per rollout (default: the task's).",
        rich_help_panel=_ROLLOUTS,
    ),
    videos: int = typer.Option(
        2, "--videos", help="Record mp4s of the first N rollouts of each task.", rich_help_panel=_ROLLOUTS
    ),
    image_size: str = typer.Option(
        None, "--image-size", help="Camera HxW (default: the training dataset's).", rich_help_panel=_ROLLOUTS
    ),
    action_steps: int = typer.Option(
        None,
        "--action-steps",
        help="Actions executed per predicted chunk (default: 4 with temporal ensembling, else 8).",
        rich_help_panel=_CHUNKS,
    ),
    sample_steps: int = typer.Option(
        4, "--sample-steps", help="Euler steps of the flow-matching sampler.", rich_help_panel=_CHUNKS
    ),
    temporal_ensemble: str = typer.Option(
        None,
        "--temporal-ensemble",
        metavar="M|off",
        help="ACT temporal ensembling with weight decay m: each executed action averages every "
        "overlapping chunk's prediction, oldest weighted most. Default for a run (--run or "
        "--server): 0.01 with 4 actions per chunk (docs/results.md has the measurements). 'off' "
        "executes chunks as predicted (8 steps), as sanity policies always do.",
        rich_help_panel=_CHUNKS,
    ),
    device: str = typer.Option(
        "cpu", "--device", help="Torch device of the policy.", rich_help_panel=_COMPUTE
    ),
    workers: int = typer.Option(1, "--workers", help="Local worker processes.", rich_help_panel=_COMPUTE),
    scheduler: str = typer.Option(
        None, "--scheduler", help="Dask scheduler address (tcp://HOST:PORT).", rich_help_panel=_COMPUTE
    ),
) -> None:
    """Evaluate a run (or the expert / zero / random / jitter sanity policy) in closed loop."""
    from pydantic import ValidationError

    from pvi_pipeline.evaluation.config import EvalConfig, resolve_execution
    from pvi_pipeline.evaluation.runner import run_eval

    check_device(device)  # before anything is written: a refused device leaves no eval_config.json
    served = _served_metadata(server) if server and not policy else None
    if served and not run:  # the run the server serves, known by its name
        run = Path(served["run"])
    tasks = _eval_tasks(task, policy, run, served)
    action_steps, temporal_ensemble = resolve_execution(
        ensembles=not policy, action_steps=action_steps, temporal_ensemble=temporal_ensemble
    )
    try:
        cfg = EvalConfig(
            out=str(out),
            tasks=tasks,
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
    check_out_folder(out, "the eval", create=True)
    result = run_eval(cfg, overwrite=overwrite)
    _print_results(result.eval_info, result.out)
    _fail_if_aborted(result.eval_info, result.out)


def _served_metadata(server: str) -> dict:
    from pvi_pipeline.serve.client import fetch_metadata

    return fetch_metadata(server)


def _eval_tasks(
    task: list[str] | None, policy: str | None, run: Path | None, served: dict | None
) -> list[str]:
    """--task as given, else the tasks the run (or the served run) was trained on."""
    from pvi_pipeline.stages.demos import resolve_tasks

    if task:
        return resolve_tasks(task)
    if policy:
        raise UserError(
            f"--task is required with --policy {policy} (a sanity policy has no training tasks), "
            "e.g. --task transfer_cube, or --task all"
        )
    if served is None and run is None:
        raise UserError("eval: give --run RUN_DIR, --server URL, or --policy expert|zero|random|jitter")
    from pvi_pipeline.evaluation.run_info import describe_run, sim_task_names

    recorded = list(served["training_tasks"]) if served else describe_run(run).training_tasks
    names = sim_task_names(recorded)
    if not names:
        raise UserError(
            f"run {run} records no sim task among its training tasks {recorded[:3]}; "
            "pass --task (`pvi-pipeline tasks` lists them)"
        )
    return names


def _print_results(info: dict, out: Path) -> None:
    for t in info["per_task"]:
        m = t["metrics"]
        lo, hi = m["pc_success_ci95"]
        label = info["labels"][t["task_id"]]
        aborted = f", {m['n_aborted']} aborted" if m.get("n_aborted") else ""
        typer.echo(
            f"{label}: {m['pc_success']:.1f}% [{lo:.0f}-{hi:.0f}] ({m['n_success']}/{m['n_episodes']}{aborted})"
        )
        for key, r in m["outcome_rates"].items():
            typer.echo(
                f"  {key}: {r['pc']:.1f}% [{r['ci95'][0]:.0f}-{r['ci95'][1]:.0f}] ({r['n']}/{r['of']})"
            )
    typer.echo(f"overall: {info['overall']['pc_success']:.1f}% -> {out}")


def _fail_if_aborted(info: dict, out: Path) -> None:
    """PartialFailure (exit 1) when rollouts were aborted: the policy diverged, so the success
    rate is not a measurement of the policy's skill. The outputs are written first."""
    aborted = info["aborted"]
    if not aborted["n"]:
        return
    first = aborted["first"]
    where = f"{first['task']} episode {first['episode_ix']} (seed {first['seed']}): {first['reason']}"
    typer.echo(f"aborted: {aborted['n']} of {aborted['of']} rollouts; first: {where}")
    raise PartialFailure(
        f"{aborted['n']} of {aborted['of']} rollouts aborted on a non-finite action (first: {where}); "
        f"they count as failures in {out}/eval_info.json. Check the run's training loss for NaN"
    )
