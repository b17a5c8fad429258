"""`pvi-pipeline status RUN`: where a training run stands, from its files alone."""

from __future__ import annotations

import json
from pathlib import Path

from pvi_pipeline.training.checkpoint import last_checkpoint, list_checkpoints
from pvi_pipeline.training.failure import FAILURE_FILE, read_failure
from pvi_pipeline.training.metrics import read_metrics


def _duration(seconds: float) -> str:
    s = int(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def run_status(run_dir: str | Path) -> str:
    """A few lines: method, step / total, last loss, checkpoints, elapsed training time, and
    whether it finished or failed (failed.json: a run stopped on a non-finite step is never done)."""
    run_dir = Path(run_dir)
    lines = [f"run {run_dir}"]
    total = None
    config_file = run_dir / "config.json"
    if config_file.is_file():
        record = json.loads(config_file.read_text())
        train = record.get("train", {})
        total = train.get("steps")
        base = record.get("base", {})
        base_txt = "from scratch" if base.get("kind") == "scratch" else f"init {base.get('path')}"
        lines.append(
            f"  method {train.get('method')} ({base_txt}), preset {train.get('preset')}, "
            f"aux {record.get('aux') or '-'}, batch {train.get('batch_size')}, world size {record.get('world_size', 1)}"
        )
    rows = read_metrics(run_dir)
    ckpts = list_checkpoints(run_dir / "checkpoints")
    last = last_checkpoint(run_dir / "checkpoints")
    step = rows[-1]["step"] if rows else (last.step if last else 0)
    progress = f"{step}/{total} ({100 * step / total:.0f}%)" if total else f"{step}"
    lines.append(f"  step {progress}")
    if rows:
        r = rows[-1]
        lines.append(
            f"  last loss {r['loss']:.4f} at step {r['step']}, lr {r.get('lr', 0):.2e}, "
            f"{r.get('steps_per_s', 0):.2f} steps/s, data wait {100 * r.get('data_wait', 0):.1f}%"
        )
        if "elapsed_s" in r:
            lines.append(f"  elapsed {_duration(r['elapsed_s'])} of training")
    if ckpts:
        shown = ", ".join(str(c.step) for c in ckpts[-5:])
        more = f" (+{len(ckpts) - 5} older)" if len(ckpts) > 5 else ""
        lines.append(f"  checkpoints {shown}{more}; last {last.step if last else '-'}")
    else:
        lines.append("  no complete checkpoint yet")
    failure = read_failure(run_dir)
    if failure is not None:
        kept = failure.get("last_checkpoint")
        kept = f"; last good checkpoint {kept}" if kept else ""
        lines.append(
            f"  FAILED at step {failure.get('step')}: {failure.get('reason') or failure.get('error')}{kept} "
            f"(the whole error: {run_dir / FAILURE_FILE})"
        )
    elif total and step >= total:
        lines.append("  done")
    return "\n".join(lines)
