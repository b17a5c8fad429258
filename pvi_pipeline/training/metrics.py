"""Training feedback on disk: `metrics.jsonl`, `loss.png`, and TensorBoard event files (`train --log
tensorboard`) with the same scalars."""

from __future__ import annotations

import json
from pathlib import Path

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"
TB_DIR = "tb"


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a line torn by a kill: ignore it
            continue
    return rows


class MetricsLog:
    """Appends one JSON line per logged step; on resume drops lines after the resumed step.

    Lines written after the last checkpoint of a killed run are recomputed by the resumed run,
    so they are cut to keep one line per step (the resumed values are bit-identical anyway).
    """

    def __init__(
        self, run_dir: Path, resume_step: int = 0, enabled: bool = True, tensorboard: bool = False
    ) -> None:
        self.path = Path(run_dir) / METRICS_FILE
        self.enabled = enabled
        self._tb = None
        if not enabled:
            return
        keep = [r for r in read_metrics(run_dir) if r.get("step", 0) <= resume_step] if resume_step else []
        self.path.write_text("".join(json.dumps(r) + "\n" for r in keep))
        if tensorboard:
            self._tb = tensorboard_writer(Path(run_dir) / TB_DIR, resume_step)

    def log(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, int | float):
                    self._tb.add_scalar(f"train/{k}", v, row["step"])

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None


def tensorboard_writer(log_dir: Path, resume_step: int):
    """A SummaryWriter on `log_dir`; a resumed run purges the events after its checkpoint step, as
    metrics.jsonl drops its lines, so the curves have one point per step."""
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(log_dir), purge_step=resume_step or None)


def check_tensorboard() -> None:
    """`--log tensorboard` needs the optional package: say how to get it before training starts."""
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        from pvi_pipeline.errors import UserError

        raise UserError(
            "--log tensorboard: the tensorboard package is not installed; "
            "pip install 'pvi-pipeline[tensorboard]' (or pip install tensorboard)"
        ) from None


def plot_loss(run_dir: Path) -> Path | None:
    """`loss.png`: training loss (raw and smoothed) and LR over steps. None if nothing is logged."""
    rows = [r for r in read_metrics(run_dir) if "loss" in r]
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    steps = np.array([r["step"] for r in rows])
    loss = np.array([r["loss"] for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, loss, alpha=0.35, label="loss")
    if len(loss) >= 5:
        k = max(2, len(loss) // 20)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1 :], smooth, label=f"mean of {k}")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if "lr" in rows[0]:
        ax2 = ax.twinx()
        ax2.plot(steps, [r["lr"] for r in rows], color="gray", lw=0.8, ls="--", label="lr")
        ax2.set_ylabel("lr")
    ax.legend(loc="upper right")
    ax.set_title(Path(run_dir).name)
    fig.tight_layout()
    out = Path(run_dir) / PLOT_FILE
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
