"""`pvi-pipeline status PATH`: progress of a feature cache or a training run."""

from __future__ import annotations

from pathlib import Path

import typer

from pvi_pipeline.errors import UserError


def command(
    path: Path = typer.Argument(..., help="A cache store (extract --out) or a run directory (train --out)."),
) -> None:
    """Show where a cache or a run stands.

    For a cache store: done / claimed / failed / pending work units, bytes on disk and ETA.
    For a run: method, step, last loss, checkpoints.
    """
    if (path / "zarr.json").exists():
        from pvi_pipeline.cache.status import store_status

        typer.echo(store_status(path))
    elif (path / "config.json").exists() or (path / "metrics.jsonl").exists():
        from pvi_pipeline.training.status import run_status

        typer.echo(run_status(path))
    else:
        raise UserError(f"{path}: neither a cache store (no zarr.json) nor a run directory (no config.json)")
