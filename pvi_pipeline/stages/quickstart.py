"""`pvi-pipeline quickstart`: the whole idea, end to end, on CPU defaults.

demos (press_button, with object poses) → extract (tiny V-JEPA2 + tiny VLM) → train a low-dim
`base` (proprio + `observation.environment_state`) → fine-tune `none` and `pvi` from it →
closed-loop eval of both → report, with each task's chance floor beside its success rate.
It is the built-in `quickstart` experiment; re-running the same command continues.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer


def command(
    out: Path = typer.Option(
        Path("quickstart_out"),
        "--out",
        help="Folder for every artifact (datasets, cache, runs, evals, report).",
    ),
    scale: float = typer.Option(
        1.0, "--scale", help="Multiply demos, training steps and rollouts (e.g. 0.2 for a smoke run)."
    ),
) -> None:
    """Run demos → extract → train base → fine-tune none and PVI → eval → report, on CPU.

    Takes about the time stated in the README on a 2-core machine. Interrupt it at any point and
    run the same command again: every stage continues where it stopped.
    """
    from pvi_pipeline.paths import check_out_folder
    from pvi_pipeline.stages.experiment import load_experiment, plan_experiment, run_plan

    check_out_folder(out, "every artifact of the quickstart")
    t0 = time.perf_counter()
    cfg = load_experiment("quickstart").scaled(scale)
    plan = plan_experiment(cfg, out)
    run_plan(plan, cfg, out)
    minutes = (time.perf_counter() - t0) / 60

    typer.secho(f"\nquickstart finished in {minutes:.1f} min. Where things are:", bold=True)
    rows = [("demo dataset (LeRobot v3.0)", plan.steps[0].output)]
    rows += [(s.title, s.output) for s in plan.steps[1:]]
    for title, path in rows:
        typer.echo(f"  {title:<28} {path}")
    typer.echo("\n" + headline_table(plan.report / "report.json"))
    typer.echo(f"full report: {plan.report / 'report.md'}")


def headline_table(report_json: Path) -> str:
    """Closed-loop success per task and run (Wilson 95 % interval) from the report's JSON."""
    import json

    runs = json.loads(report_json.read_text())
    tasks = list(next(iter(runs.values()))["tasks"])
    width = max(len(t) for t in [*tasks, "average"]) + 2
    lines = [
        "success % [95 % interval] (successes/rollouts)",
        "".ljust(width) + "".join(f"{r:<24}" for r in runs),
    ]
    for task in tasks:
        cells = []
        for run in runs.values():
            t = run["tasks"][task]
            lo, hi = t["ci95"]
            cells.append(f"{t['pc_success']:.0f} [{lo:.0f}-{hi:.0f}] ({t['successes']}/{t['n']})".ljust(24))
        lines.append(task.ljust(width) + "".join(cells))
    lines.append("average".ljust(width) + "".join(f"{run['average']:.1f}".ljust(24) for run in runs.values()))
    lines += _floor_lines(runs, tasks)
    return "\n".join(lines)


def _floor_lines(runs: dict, tasks: list[str]) -> list[str]:
    """Each task's chance floor, and which runs clear it: Wilson lower bound above its upper bound."""
    lines = []
    for task in tasks:
        floor = next(iter(runs.values()))["tasks"][task].get("chance_floor")
        if floor is None:
            continue
        above = [name for name, run in runs.items() if run["tasks"][task]["ci95"][0] > floor["ci95"][1]]
        lines.append(
            f"chance floor {task}: {floor['successes']}/{floor['n']} (<= {floor['ci95'][1]:.1f} %, "
            f"zero + random + jitter); runs above it: {', '.join(repr(a) for a in above) or 'no run'}"
        )
    return lines
