"""`pvi-pipeline tasks` stage."""

import typer
from typer.testing import CliRunner

from pvi_pipeline.sim import list_tasks
from pvi_pipeline.stages import tasks as tasks_stage


def _app():
    app = typer.Typer()
    app.command("tasks")(tasks_stage.command)
    app.command("noop")(lambda: None)  # two commands so "tasks" stays a subcommand
    return app


def test_names_one_per_line():
    result = CliRunner().invoke(_app(), ["tasks", "--names"])
    assert result.exit_code == 0, result.output
    assert result.output.split() == list_tasks()


def test_table_has_every_task():
    result = CliRunner().invoke(_app(), ["tasks"])
    assert result.exit_code == 0, result.output
    for name in list_tasks():
        assert name in result.output
    assert "memory" in result.output and "instruction" in result.output
