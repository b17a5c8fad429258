"""The `pvi-pipeline` command line. Each command lives in `pvi_pipeline/stages/<name>.py`."""

from __future__ import annotations

import importlib
import os
import sys

import typer

from pvi_pipeline.errors import PREEMPTED_EXIT_CODE, USER_ERROR_EXIT_CODE, Preempted, UserError

os.environ.setdefault("MUJOCO_GL", "egl")

app = typer.Typer(
    help=(
        "Plug-in Visual Injection for VLA action experts.\n\n"
        "Stages: demos (scripted MuJoCo demos as LeRobot datasets) -> extract (frozen V-JEPA2 / "
        "DINOv2 / VLM features into a Zarr cache) -> train (PVI and the other injection methods "
        "from the cache) -> eval (closed-loop MuJoCo rollouts) -> report. "
        "`pvi-pipeline quickstart` runs them all on CPU defaults."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# (command name, module under pvi_pipeline.stages). One line per stage.
COMMANDS: list[tuple[str, str]] = [
    ("tasks", "tasks"),
    ("demos", "demos"),
    ("extract", "extract"),
    ("train", "train"),
    ("eval", "eval"),
    ("serve", "serve"),
    ("report", "report"),
    ("params", "params"),
    ("status", "status"),
    ("probe", "probe"),
    ("experiment", "experiment"),
    ("quickstart", "quickstart"),
]


def _register() -> None:
    for name, module in COMMANDS:
        mod = importlib.import_module(f"pvi_pipeline.stages.{module}")
        app.command(name)(mod.command)


_register()


def main() -> None:
    try:
        app()
    except UserError as err:
        typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
        sys.exit(USER_ERROR_EXIT_CODE)
    except Preempted as err:
        typer.secho(f"pre-empted: {err}", fg=typer.colors.YELLOW, err=True)
        sys.exit(PREEMPTED_EXIT_CODE)
