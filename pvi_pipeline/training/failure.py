"""`runs/NAME/failed.json`: why a training run stopped with an error it cannot train past.

Written when training stops on a non-finite loss or gradient, so `pvi-pipeline status RUN` says
the run failed instead of reading its steps as progress; removed when a later `train` on the
folder starts training again.
"""

from __future__ import annotations

import json
from pathlib import Path

from pvi_pipeline.atomic import write_json_atomic

FAILURE_FILE = "failed.json"


def record_failure(run_dir: Path, step: int, reason: str, message: str, last_checkpoint: str | None) -> None:
    """reason: a few words for `status`; message: the whole error as `train` printed it."""
    write_json_atomic(
        Path(run_dir) / FAILURE_FILE,
        {"step": step, "reason": reason, "error": message, "last_checkpoint": last_checkpoint},
    )


def read_failure(run_dir: Path) -> dict | None:
    """The failure record, or None; a torn or foreign file still reads as a failure."""
    path = Path(run_dir) / FAILURE_FILE
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError:
        record = None
    if not isinstance(record, dict):
        return {"step": None, "reason": f"{path} is unreadable", "last_checkpoint": None}
    return record


def clear_failure(run_dir: Path) -> None:
    (Path(run_dir) / FAILURE_FILE).unlink(missing_ok=True)
