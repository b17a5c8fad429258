"""`pvi-pipeline status PATH`: progress of a feature cache or a training run; `--verify` reads
and checks every chunk file of a cache."""

from __future__ import annotations

from pathlib import Path

import typer

from pvi_pipeline.errors import UserError


def command(
    path: Path = typer.Argument(..., help="A cache store (extract --out) or a run directory (train --out)."),
    verify: bool = typer.Option(
        False,
        "--verify",
        help="Cache stores: read every chunk file of every committed unit and check its checksum, "
        "size and values; name each damaged unit and sample (exit 2 if any). Writes nothing.",
    ),
) -> None:
    """Show where a cache or a run stands.

    For a cache store: done / claimed / failed / pending work units, bytes on disk, ETA and
    whether its chunks carry checksums. For a run: method, step, last loss, checkpoints.
    """
    if (path / "zarr.json").exists():
        from pvi_pipeline.cache.status import store_status, verify_store

        typer.echo(store_status(path))
        if verify:
            report, damaged = verify_store(path)
            typer.echo(report)
            if damaged is not None:
                raise damaged
    elif (path / "config.json").exists() or (path / "metrics.jsonl").exists():
        if verify:
            raise UserError(
                f"status --verify: {path} is a run directory; --verify checks a cache store (extract --out)"
            )
        from pvi_pipeline.training.status import run_status

        typer.echo(run_status(path))
    else:
        raise UserError(f"{path}: neither a cache store (no zarr.json) nor a run directory (no config.json)")
