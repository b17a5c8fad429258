"""`pvi-pipeline report`: eval folders -> markdown tables and PNG charts.

    pvi-pipeline report evals/none evals/pvi --out report/ --baseline none

Writes REPORT_DIR/report.md (per-task success table of the methods side by side, average and
Δ vs the baseline, Wilson 95 % intervals, parameter breakdown of the runs), success.png,
loss.png (from each run's metrics.jsonl) and report.json, each replaced atomically (a killed
report leaves the previous files). Idempotent. Evals with aborted rollouts are marked.
"""

from __future__ import annotations

from pathlib import Path

import typer


def command(
    evals: list[Path] = typer.Argument(
        ..., help="Eval folders (`pvi-pipeline eval --out`); names label the columns."
    ),
    out: Path = typer.Option(..., "--out", help="Report folder (report.md, success.png, loss.png)."),
    baseline: str = typer.Option(
        None, "--baseline", help="Eval folder name the Δ row compares to (default: the first)."
    ),
) -> None:
    """Compare evals: per-task success table with Wilson intervals, parameters and loss curves."""
    from pvi_pipeline.evaluation.report import build_report
    from pvi_pipeline.paths import check_out_folder

    check_out_folder(out, "the report")
    path = build_report(evals, out, baseline=baseline)
    typer.echo(f"report -> {path}")
