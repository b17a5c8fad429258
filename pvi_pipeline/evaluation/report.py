"""`report`: several eval dirs -> `report.md` + PNG charts.

    build_report(["evals/none", "evals/pvi"], "report/", baseline="none")

Writes `report.md` with (1) a per-task success table, methods side by side, in the shape of the
paper's Table 1 (average success and Δ vs the baseline in percentage points), each cell with its
Wilson 95 % interval so small differences are not over-read, and a last column with each task's
chance floor (how often zero/random/jitter policies "succeed", `pvi_pipeline.sim.floors`); (2) the
parameter breakdown of each run; (3) links to `success.png` (bars with Wilson error bars) and
`loss.png` (each run's metrics.jsonl). Each column is labelled by its eval folder's name. An
eval with aborted rollouts (a policy that produced non-finite actions) is marked in its cells and
listed under the table. Every file is written atomically: a killed report leaves the previous one.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from pvi_pipeline.atomic import replacing, write_text_atomic
from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation.config import load_eval_config
from pvi_pipeline.evaluation.eval_info import outcome_rates
from pvi_pipeline.evaluation.rollouts import parse_outcome, read_rollouts
from pvi_pipeline.evaluation.wilson import wilson_interval

UNSEEN_MARK = "†"
ABORTED_MARK = "⚠"
FLOOR_COLUMN = "chance floor"
CEILING_COLUMN = "current-frame ceiling"


@dataclass
class TaskResult:
    successes: int
    n: int
    in_training_tasks: bool
    aborted: int = 0  # rollouts stopped on a non-finite action (counted as failures)

    @property
    def pc(self) -> float:
        return 100.0 * self.successes / self.n if self.n else float("nan")

    @property
    def ci95(self) -> tuple[float, float]:
        lo, hi = wilson_interval(self.successes, self.n)
        return 100.0 * lo, 100.0 * hi


@dataclass
class EvalSummary:
    """One eval dir: its label (folder name), what it evaluated and per-task results (task order kept)."""

    label: str
    path: Path
    method: str
    run: Path | None
    tasks: dict[str, TaskResult] = field(default_factory=dict)
    # task -> the eval_info `outcome_rates` of its rollouts (tasks with boolean outcomes only)
    outcomes: dict[str, dict] = field(default_factory=dict)
    # task -> boolean outcome -> (successes, rollouts) among the rollouts where it is true: e.g.
    # how many of the rollouts that went for the cued cube lifted it (grasp apart from memory)
    success_given: dict[str, dict[str, tuple[int, int]]] = field(default_factory=dict)
    # task -> "cue=left went_for=right" -> rollouts: the combinations of its text outcomes
    outcome_counts: dict[str, dict[str, int]] = field(default_factory=dict)
    first_abort: str = ""  # "task episode i: reason" of the first aborted rollout, "" if none

    @property
    def aborted(self) -> int:
        return sum(r.aborted for r in self.tasks.values())

    @property
    def average(self) -> float:
        """Mean over tasks of the per-task success rate (the paper's "Average success")."""
        values = [r.pc for r in self.tasks.values()]
        return sum(values) / len(values) if values else float("nan")


def load_eval_dir(path: str | Path) -> EvalSummary:
    path = Path(path)
    saved = load_eval_config(path)
    rows = read_rollouts(path).to_pylist()
    if not rows:
        raise UserError(f"{path}/rollouts.parquet: no rollouts")
    tasks: dict[str, TaskResult] = {}
    for r in rows:
        res = tasks.setdefault(r["task"], TaskResult(0, 0, bool(r["in_training_tasks"])))
        res.successes += int(r["success"])
        res.n += 1
        res.aborted += int(bool(r["aborted"]))
    # "run": the folder eval read (None for a served run known by name only); older evals lack it
    run = saved["run"] if "run" in saved else saved.get("config", {}).get("run")
    per_task = {
        t: [(parse_outcome(r), bool(r["success"])) for r in rows if r["task"] == t and r.get("outcome")]
        for t in tasks
    }
    outcomes_of = {t: [o for o, _ in pairs] for t, pairs in per_task.items()}
    outcomes = {t: rates for t, o in outcomes_of.items() if (rates := outcome_rates(o))}
    return EvalSummary(
        label=path.name,
        path=path,
        method=saved.get("method", "?"),
        run=Path(run) if run else None,
        tasks=tasks,
        outcomes=outcomes,
        success_given={
            t: {key: _success_where(per_task[t], key) for key in rates} for t, rates in outcomes.items()
        },
        outcome_counts={t: counts for t, o in outcomes_of.items() if (counts := _text_outcome_counts(o))},
        first_abort=_first_abort(rows),
    )


def _first_abort(rows: list[dict]) -> str:
    for r in rows:
        if r["aborted"]:
            return f"`{r['task']}` episode {r['episode_ix']}: {r.get('abort_reason') or 'non-finite action'}"
    return ""


def aborted_lines(evals: list[EvalSummary]) -> list[str]:
    """One warning per eval with aborted rollouts (its success rate measures a diverged policy)."""
    lines = [
        f"- {ABORTED_MARK} {e.label}: {e.aborted} of {sum(r.n for r in e.tasks.values())} rollouts aborted "
        f"on a non-finite action, counted as failures (first: {e.first_abort})"
        for e in evals
        if e.aborted
    ]
    return [*lines, ""] if lines else []


def _success_where(pairs: list[tuple[dict, bool]], key: str) -> tuple[int, int]:
    chosen = [success for outcome, success in pairs if outcome[key]]
    return sum(chosen), len(chosen)


def _text_outcome_counts(outcomes: list[dict]) -> dict[str, int]:
    """Rollouts per combination of the non-boolean outcomes (None reads "none"), most common first."""
    combos = Counter(
        " ".join(f"{k}={'none' if v is None else v}" for k, v in outcome.items() if not isinstance(v, bool))
        for outcome in outcomes
    )
    combos.pop("", None)
    return dict(sorted(combos.items(), key=lambda kv: (-kv[1], kv[0])))


def outcome_table(evals: list[EvalSummary]) -> str | None:
    """Markdown: one row per (task, boolean outcome), one column per eval, and the task's
    current-frame ceiling; None when no eval has outcomes."""
    keys = list(dict.fromkeys((t, k) for e in evals for t, rates in e.outcomes.items() for k in rates))
    if not keys:
        return None
    lines = [
        "| Task | outcome | " + " | ".join(map(column_title, evals)) + f" | {CEILING_COLUMN} |",
        "|" + "---|" * (len(evals) + 3),
    ]
    for task, key in keys:
        rates = [e.outcomes.get(task, {}).get(key) for e in evals]
        cells = [_rate_cell(r["n"], r["of"]) if r else "–" for r in rates]
        ceiling = current_frame_ceiling(task)
        cells.append("–" if ceiling is None else f"{100 * ceiling:.0f}")
        lines.append(f"| `{task}` | {key} | " + " | ".join(cells) + " |")
        given = [_rate_cell(*e.success_given.get(task, {}).get(key, (0, 0))) for e in evals]
        lines.append(f"| `{task}` | success where {key} | " + " | ".join(given) + " | – |")
    return "\n".join(lines)


def _rate_cell(k: int, n: int) -> str:
    """ "pc [lo–hi] (k/n)" with the Wilson 95 % interval; "–" when nothing was counted."""
    if n == 0:
        return "–"
    lo, hi = wilson_interval(k, n)
    return f"{100 * k / n:.1f} [{100 * lo:.0f}–{100 * hi:.0f}] ({k}/{n})"


def outcome_counts_lines(evals: list[EvalSummary]) -> list[str]:
    """One bullet per (eval, task) with the rollouts per combination of text outcomes."""
    return [
        f"- {e.label}, `{task}`: " + "; ".join(f"{combo} ×{n}" for combo, n in counts.items())
        for e in evals
        for task, counts in e.outcome_counts.items()
    ]


def _fmt_pc(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.1f}"


def _fmt_delta(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:+.2f}"


def success_table(evals: list[EvalSummary], baseline: str) -> str:
    """Markdown: one row per task, one column per eval and the chance floor; average and Δ vs
    baseline rows (pp)."""
    base = next(e for e in evals if e.label == baseline)
    tasks = list(dict.fromkeys(t for e in evals for t in e.tasks))
    # Memory tasks: the best a policy without history can do, beside the floor.
    ceilings = {t: current_frame_ceiling(t) for t in tasks}
    show_ceiling = any(c is not None for c in ceilings.values())
    extra = [FLOOR_COLUMN] + ([CEILING_COLUMN] if show_ceiling else [])
    header = "| Task | " + " | ".join([*map(column_title, evals), *extra]) + " |"
    lines = [header, "|" + "---|" * (len(evals) + 1 + len(extra))]
    for task in tasks:
        cells = []
        for e in evals:
            r = e.tasks.get(task)
            if r is None:
                cells.append("–")
                continue
            lo, hi = r.ci95
            mark = f" {UNSEEN_MARK}" if not r.in_training_tasks else ""
            if r.aborted:
                mark += f" {ABORTED_MARK} {r.aborted} aborted"
            others = [x.tasks[task] for x in evals if task in x.tasks and x is not e]
            value = f"**{r.pc:.1f}**" if _clearly_best(r, others) else f"{r.pc:.1f}"
            cells.append(f"{value} [{lo:.0f}–{hi:.0f}] ({r.successes}/{r.n}){mark}")
        cells.append(floor_cell(task))
        if show_ceiling:
            cells.append("–" if ceilings[task] is None else f"{100 * ceilings[task]:.0f}")
        lines.append(f"| `{task}` | " + " | ".join(cells) + " |")
    dashes = ["–"] * len(extra)
    lines.append(
        "| **Average success** | " + " | ".join([*(_fmt_pc(e.average) for e in evals), *dashes]) + " |"
    )
    deltas = ["–" if e is base else _fmt_delta(e.average - base.average) for e in evals]
    lines.append(f"| Δ vs. {base.label} (pp) | " + " | ".join([*deltas, *dashes]) + " |")
    return "\n".join(lines)


def column_title(e: EvalSummary) -> str:
    """`label (method)`, or the label alone when it already is the method's name; marked when
    some of its rollouts were aborted."""
    title = e.label if e.label == e.method else f"{e.label} ({e.method})"
    return f"{title} {ABORTED_MARK}" if e.aborted else title


def _clearly_best(r: TaskResult, others: list[TaskResult]) -> bool:
    """Bold only a result whose Wilson interval lies above every other column's: a higher rate
    with overlapping intervals is within noise (e.g. 3/4 vs 2/4)."""
    return bool(others) and all(r.ci95[0] > o.ci95[1] for o in others)


def current_frame_ceiling(task: str) -> float | None:
    """The task's current-frame ceiling (`TaskSpec.current_frame_ceiling`); None for a task whose
    current frame suffices, or one not in the suite."""
    from pvi_pipeline.sim.tasks import get_task, list_tasks

    return get_task(task).current_frame_ceiling if task in list_tasks() else None


def task_floor(task: str) -> dict | None:
    """The task's measured chance floor (`pvi_pipeline.sim.floors`), None if never measured."""
    from pvi_pipeline.sim.floors import chance_floor

    return chance_floor(task)


def floor_cell(task: str) -> str:
    """The floor in the table's cell style; one decimal on the bounds, the floor is near 0."""
    entry = task_floor(task)
    if entry is None:
        return "n/a"
    successes, n = entry["successes"], entry["rollouts"]
    lo, hi = wilson_interval(successes, n)
    return f"{100 * successes / n:.1f} [{100 * lo:.1f}–{100 * hi:.1f}] ({successes}/{n})"


def _floor_json(task: str) -> dict | None:
    entry = task_floor(task)
    if entry is None:
        return None
    lo, hi = wilson_interval(entry["successes"], entry["rollouts"])
    return {"successes": entry["successes"], "n": entry["rollouts"], "ci95": (100 * lo, 100 * hi)}


def param_table(evals: list[EvalSummary]) -> str:
    """Markdown parameter breakdown of each run in the paper's rows (VLM, Main DiT, Others, Aux
    encoder, Plug-in branch, total; trainable | total), via `models.params.param_breakdown`."""
    columns = {e.label: run_param_breakdown(e.run) for e in evals if e.run is not None}
    if not columns:
        return "_No run folders among the evals (sanity policies, or served runs evaluated without --run)._"
    from pvi_pipeline.models.params import ROWS

    lines = [
        "| Quantity | " + " | ".join(f"{label} (trainable \\| total)" for label in columns) + " |",
        "|" + "---|" * (len(columns) + 1),
    ]
    for row in (*ROWS, "Total model"):
        cells = []
        for bd in columns.values():
            r = bd["total"] if row == "Total model" else bd["rows"][row]
            cells.append(f"{_fmt_count(r['trainable'])} \\| {_fmt_count(r['total'])}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines.append(
        "| Trainable ratio | "
        + " | ".join(f"{100 * bd['trainable_ratio']:.2f}%" for bd in columns.values())
        + " |"
    )
    return "\n".join(lines)


def _fmt_count(n: int) -> str:
    for unit, scale in (("B", 1e9), ("M", 1e6), ("K", 1e3)):
        if abs(n) >= scale:
            return f"{n / scale:.3f}{unit}"
    return str(int(n))


def run_param_breakdown(run_dir: Path) -> dict:
    """Breakdown of a run from its config.json (built on the meta device: no weights read).

    The trainable set is the method's own (`make_method`), so it is right even though a loaded
    run is frozen for eval; VLM and aux encoder totals come from their recorded specs.
    """
    import torch

    from pvi_pipeline.evaluation.run_info import read_run_record
    from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead
    from pvi_pipeline.models.params import param_breakdown
    from pvi_pipeline.schemas.run import RunRecord
    from pvi_pipeline.training.factory import record_aux_grids

    record = read_run_record(run_dir)
    train = record.get("train", {})
    cfg = ActionHeadConfig(**record["head"])
    vlm_params = int(record.get("vlm", {}).get("num_params", 0))
    aux_params = {
        n: int(s.get("num_params", 0))
        for n, s in record.get("encoders", {}).items()
        if n in (record.get("aux") or [])
    }
    if train.get("method") == "base":  # the head trained from scratch: every parameter trains
        with torch.device("meta"):
            head = FlowMatchingActionHead(cfg)
        return param_breakdown(head, vlm_params=vlm_params)
    return param_breakdown(
        cfg,
        method=train["method"],
        aux_dims=record.get("aux_dims") or {},
        vlm_params=vlm_params,
        aux_params=aux_params,
        zero_init=train.get("zero_init", True),
        freeze_projector=train.get("freeze_projector", False),
        # the position code is part of the branch's parameters (and trains under a frozen projector)
        aux_grids=record_aux_grids(RunRecord.model_validate(record)),
    )


def plot_success(evals: list[EvalSummary], path: Path) -> Path:
    """Grouped bars: success (%) per task and method, Wilson 95 % intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(dict.fromkeys(t for e in evals for t in e.tasks))
    width = 0.8 / len(evals)
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(tasks) * len(evals) ** 0.5 + 2), 3.6))
    for i, e in enumerate(evals):
        pc = np.array([e.tasks[t].pc if t in e.tasks else np.nan for t in tasks])
        ci = np.array([e.tasks[t].ci95 if t in e.tasks else (np.nan, np.nan) for t in tasks])
        err = np.abs(np.stack([pc - ci[:, 0], ci[:, 1] - pc]))
        ax.bar(x + (i - (len(evals) - 1) / 2) * width, pc, width, yerr=err, capsize=3, label=e.label)
    ax.set_xticks(
        x,
        [
            t
            + (
                ""
                if all(e.tasks.get(t, TaskResult(0, 0, True)).in_training_tasks for e in evals)
                else f" {UNSEEN_MARK}"
            )
            for t in tasks
        ],
        rotation=20,
        ha="right",
    )
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)  [Wilson 95% CI]")
    # Beside the axes, not over the bars: a study with many runs has bars up to its top.
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    _save_figure(fig, path, dpi=120, bbox_inches="tight")
    return path


def _save_figure(fig, path: Path, **options) -> None:
    """savefig through a temp file: a kill or an error mid-write leaves the previous PNG."""
    import matplotlib.pyplot as plt

    try:
        with replacing(path, suffix=".tmp.png") as tmp:
            fig.savefig(tmp, format="png", **options)
    finally:
        plt.close(fig)


def loss_curves(evals: list[EvalSummary]) -> dict[str, tuple[list[int], list[float]]]:
    """label -> (steps, losses) from each run's metrics.jsonl. A fine-tune of a base run starts
    where its base stopped (the base's checkpoint step), so its curve continues the base's
    instead of being drawn over it from step 0."""
    from pvi_pipeline.evaluation.run_info import read_run_record
    from pvi_pipeline.training.metrics import read_metrics

    curves = {}
    for e in evals:
        if e.run is None:
            continue
        rows = [r for r in read_metrics(e.run) if "step" in r and "loss" in r]
        if not rows:
            continue
        try:
            base = read_run_record(e.run).get("base") or {}
        except UserError:
            base = {}
        offset = int(base.get("checkpoint_step") or 0) if base.get("kind") == "run" else 0
        curves[e.label] = ([offset + r["step"] for r in rows], [r["loss"] for r in rows])
    return curves


def loss_figure(curves: dict[str, tuple[list[int], list[float]]]):
    """The loss chart: log y axis with 1-2-5 ticks labelled (a log axis with only decade ticks
    shows one or two labels over a typical loss range)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import LogLocator, StrMethodFormatter

    fig, ax = plt.subplots(figsize=(5, 3.4))
    for label, (steps, losses) in curves.items():
        ax.plot(steps, losses, label=label)
    ax.set_xlabel("step (fine-tunes continue from their base's step)")
    ax.set_ylabel("flow-matching loss")
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(StrMethodFormatter("{x:g}"))
    ax.yaxis.set_minor_formatter(StrMethodFormatter(""))
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_losses(evals: list[EvalSummary], path: Path) -> Path | None:
    """Training loss vs step for every run with a metrics.jsonl; None when there is none."""
    curves = loss_curves(evals)
    if not curves:
        return None
    _save_figure(loss_figure(curves), path, dpi=120)
    return path


def _outcome_section(evals: list[EvalSummary]) -> list[str]:
    table = outcome_table(evals)
    if table is None:
        return []
    return [
        "## Task outcomes beside success",
        "",
        "What the tasks record about each rollout beside success (e.g. `chose_cued_side`: the policy "
        "went for the cued cube first, memory apart from grasping), % with Wilson 95 % intervals; "
        "`success where X`: success among the rollouts where X holds (of those that went for the cued cube, "
        "how many lifted it).",
        "",
        table,
        "",
        *(
            [
                "Rollouts per combination of the text outcomes (e.g. the cue and the cube gone for):",
                "",
                *counts,
                "",
            ]
            if (counts := outcome_counts_lines(evals))
            else []
        ),
    ]


def build_report(eval_dirs: list[str | Path], out: str | Path, baseline: str | None = None) -> Path:
    """Write `<out>/report.md`, `success.png` and (if any run has metrics) `loss.png`."""
    if not eval_dirs:
        raise UserError("report needs at least one eval folder")
    evals = [load_eval_dir(d) for d in eval_dirs]
    labels = [e.label for e in evals]
    if len(set(labels)) != len(labels):
        raise UserError(f"eval folders must have distinct names (they label the columns): {labels}")
    baseline = baseline or labels[0]
    if baseline not in labels:
        raise UserError(f"--baseline {baseline!r} is not one of the eval folders: {', '.join(labels)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plot_success(evals, out / "success.png")
    loss_png = plot_losses(evals, out / "loss.png")
    n = sorted({r.n for e in evals for r in e.tasks.values()})
    parts = [
        "# Evaluation report",
        "",
        f"Success rates (%) per task over {', '.join(map(str, n))} rollouts each, with Wilson 95 % intervals "
        f"[lo–hi] and successes/rollouts. Bold: best per task, only where its interval lies above every other run's. {UNSEEN_MARK}: a task the run never trained on. "
        f"Δ: average success minus the baseline's ({baseline}), in percentage points; overlapping intervals "
        f"mean a difference is within noise. {FLOOR_COLUMN.capitalize()}: how often policies that do not try "
        "(zero, random and jittering joint targets, pooled) score a success on the task, with its Wilson 95 % "
        "interval; a success rate is evidence of skill only well above it.",
        "",
        success_table(evals, baseline),
        "",
        *aborted_lines(evals),
        "![success per task](success.png)",
        "",
        *_outcome_section(evals),
        "## Parameters",
        "",
        param_table(evals),
        "",
        "## Training loss",
        "",
        "![loss curves](loss.png)" if loss_png else "_No metrics.jsonl in the evaluated runs._",
        "",
        "## Sources",
        "",
        *[
            f"- {e.label}: `{e.path}` (method {e.method}" + (f", run `{e.run}`)" if e.run else ")")
            for e in evals
        ],
        "",
    ]
    report = out / "report.md"
    write_text_atomic(report, "\n".join(parts))
    write_text_atomic(
        out / "report.json",
        json.dumps(
            {
                e.label: {
                    "method": e.method,
                    "average": e.average,
                    "aborted": e.aborted,
                    "first_abort": e.first_abort or None,
                    "tasks": {
                        t: {
                            "successes": r.successes,
                            "n": r.n,
                            "pc_success": r.pc,
                            "ci95": r.ci95,
                            "in_training_tasks": r.in_training_tasks,
                            "aborted": r.aborted,
                            "chance_floor": _floor_json(t),
                        }
                        for t, r in e.tasks.items()
                    },
                    "outcome_rates": e.outcomes,
                    "success_where": {
                        t: {key: {"successes": k, "n": n} for key, (k, n) in given.items()}
                        for t, given in e.success_given.items()
                    },
                    "outcome_counts": e.outcome_counts,
                }
                for e in evals
            },
            indent=2,
        ),
    )
    return report
