"""The rollouts table and the resume machinery.

Each finished rollout is written as its own one-row parquet file in `<out>/rollouts_parts/`
(temporary name, then `os.replace`), so a killed eval loses at most the rollouts in flight and a
re-run skips every part already on disk. `merge_rollouts` then writes `<out>/rollouts.parquet`
atomically, sorted by (task order, episode_ix), so an interrupted-then-resumed eval and an
uninterrupted one give the same table (up to the wall-clock `time_s` column).
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pvi_pipeline.atomic import replacing
from pvi_pipeline.errors import UserError

PARTS_DIR = "rollouts_parts"
ROLLOUTS_FILE = "rollouts.parquet"


@dataclass
class RolloutRecord:
    """One finished rollout (one row of `rollouts.parquet`)."""

    task: str
    episode_ix: int  # index of the rollout within its task, 0..episodes-1
    seed: int  # env reset seed (see `seeds.py`)
    success: bool
    steps: int  # env steps taken (stops at the first success or at max_steps)
    time_s: float  # wall time of the rollout, policy included
    in_training_tasks: bool  # False: the run never trained on this task ("unseen")
    policy: str  # run dir name or sanity policy name
    video: str = ""  # path relative to the eval dir, "" when not recorded
    aborted: bool = False  # stopped early on a non-finite policy action (counted as a failure)
    outcome: str = ""  # JSON of the task's `outcome()` ("" for tasks without one, and old evals)
    abort_reason: str = ""  # why an aborted rollout stopped, e.g. "step 3: non-finite action (...)"


def parse_outcome(row: dict) -> dict:
    """The task's outcome dict of a rollouts-table row ({} for tasks without one, and old evals)."""
    return json.loads(row["outcome"]) if row.get("outcome") else {}


SCHEMA = pa.schema(
    [
        ("task", pa.string()),
        ("episode_ix", pa.int64()),
        ("seed", pa.int64()),
        ("success", pa.bool_()),
        ("steps", pa.int64()),
        ("time_s", pa.float64()),
        ("in_training_tasks", pa.bool_()),
        ("policy", pa.string()),
        ("video", pa.string()),
        ("aborted", pa.bool_()),
        ("outcome", pa.string()),
        ("abort_reason", pa.string()),
    ]
)
# Columns added after evals were made: older tables and parts read without them (as "").
_OPTIONAL_COLUMNS = {"abort_reason"}


def _part_name(task: str, episode_ix: int) -> str:
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", task):
        raise UserError(f"task name {task!r}: only letters, digits, '_', '-' and '.' are allowed")
    return f"{task}__{episode_ix:06d}.parquet"


def _atomic_write_table(table: pa.Table, path: Path) -> None:
    # not tempfile.mkstemp: its 0600 files are unreadable to a team sharing the folder
    with replacing(path) as tmp:
        pq.write_table(table, tmp)


def write_part(out_dir: str | Path, record: RolloutRecord) -> Path:
    """Commit one finished rollout; visible to `finished_rollouts` only once complete."""
    path = Path(out_dir) / PARTS_DIR / _part_name(record.task, record.episode_ix)
    _atomic_write_table(pa.Table.from_pylist([asdict(record)], schema=SCHEMA), path)
    return path


def finished_rollouts(out_dir: str | Path) -> set[tuple[str, int]]:
    """(task, episode_ix) of every committed part."""
    parts = Path(out_dir) / PARTS_DIR
    done: set[tuple[str, int]] = set()
    for f in parts.glob("*.parquet") if parts.is_dir() else []:
        task, _, ix = f.stem.rpartition("__")
        if task and ix.isdigit():
            done.add((task, int(ix)))
    return done


def read_parts(out_dir: str | Path) -> list[RolloutRecord]:
    parts = Path(out_dir) / PARTS_DIR
    records = []
    for f in sorted(parts.glob("*.parquet")) if parts.is_dir() else []:
        try:
            rows = pq.read_table(f, schema=SCHEMA).to_pylist()
        except (pa.ArrowInvalid, OSError) as err:
            raise UserError(
                f"{f}: unreadable rollout part ({err}); delete it to re-run that rollout"
            ) from err
        records.extend(
            RolloutRecord(
                **(row | {"outcome": row["outcome"] or "", "abort_reason": row["abort_reason"] or ""})
            )
            for row in rows
        )
    return records


def merge_rollouts(
    out_dir: str | Path, task_order: list[str], keep: set[tuple[str, int]] | None = None
) -> pa.Table:
    """Write `<out>/rollouts.parquet` from the parts (atomic), sorted by task order then episode_ix.

    keep: the (task, episode_ix) this eval plans; parts outside it (an earlier, larger
    --episodes) stay on disk but are left out of the table.
    """
    records = [r for r in read_parts(out_dir) if keep is None or (r.task, r.episode_ix) in keep]
    rank = {t: i for i, t in enumerate(task_order)}
    records.sort(key=lambda r: (rank.get(r.task, len(rank)), r.task, r.episode_ix))
    table = pa.Table.from_pylist([asdict(r) for r in records], schema=SCHEMA)
    _atomic_write_table(table, Path(out_dir) / ROLLOUTS_FILE)
    return table


def read_rollouts(out_dir: str | Path) -> pa.Table:
    path = Path(out_dir) / ROLLOUTS_FILE
    if not path.is_file():
        raise UserError(f"{path}: no rollouts table (run `pvi-pipeline eval --out {out_dir}` first)")
    table = pq.read_table(path)
    missing = set(SCHEMA.names) - _OPTIONAL_COLUMNS - set(table.column_names)
    if missing:
        raise UserError(f"{path}: missing columns {sorted(missing)}")
    return table
