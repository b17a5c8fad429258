"""`pvi-pipeline tasks`: list the sim task suite (read-only, nothing is written)."""

from __future__ import annotations

import json
from importlib import resources

import typer


def expert_success() -> dict[str, dict]:
    """Measured scripted-expert success per task (bench/bench_experts.py), {} if not measured."""
    path = resources.files("pvi_pipeline.sim").joinpath("expert_success.json")
    if not path.is_file():
        return {}
    return json.loads(path.read_text())


def command(
    names: bool = typer.Option(False, "--names", help="Print only the task names, one per line."),
) -> None:
    """List the MuJoCo ALOHA task suite: name, family, instruction, episode length, expert success,
    chance floor (zero/random/jitter successes pooled, with the Wilson 95 % upper bound) and, for
    memory tasks, the current-frame ceiling (the best a policy without history can do)."""
    from pvi_pipeline.sim import get_task, list_tasks
    from pvi_pipeline.sim.floors import chance_floor, format_floor

    if names:
        for name in list_tasks():
            typer.echo(name)
        return
    measured = expert_success()
    rows = [("name", "family", "steps", "expert", "chance floor", "current-frame ceiling", "instruction")]
    for name in list_tasks():
        spec = get_task(name)
        entry = measured.get(name)
        success = f"{entry['success_rate']:.0%} ({entry['seeds']})" if entry else "n/a"
        floor = format_floor(chance_floor(name))
        ceiling = "-" if spec.current_frame_ceiling is None else f"{spec.current_frame_ceiling:.0%}"
        rows.append((spec.name, spec.family, str(spec.max_steps), success, floor, ceiling, spec.instruction))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:
        typer.echo(
            "  ".join(cell.ljust(w) for cell, w in zip(row[:-1], widths, strict=True)) + "  " + row[-1]
        )
