"""`report` from two real eval dirs: table with averages, Δ and Wilson intervals, PNG charts, CLI."""

import json
import struct

import pytest
import typer
from typer.testing import CliRunner

from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation.config import EvalConfig
from pvi_pipeline.evaluation.report import build_report, floor_cell
from pvi_pipeline.evaluation.runner import run_eval
from pvi_pipeline.evaluation.wilson import wilson_interval
from pvi_pipeline.sim.floors import chance_floor
from pvi_pipeline.stages import eval as eval_stage
from pvi_pipeline.stages import report as report_stage


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


@pytest.fixture(scope="module")
def two_evals(tmp_path_factory):
    root = tmp_path_factory.mktemp("evals")
    app = typer.Typer()
    app.command()(eval_stage.command)
    runner = CliRunner()
    for name in ("zero", "expert"):
        res = runner.invoke(
            app,
            [
                "--policy",
                name,
                "--task",
                "transfer_cube",
                "--episodes",
                "2",
                "--videos",
                "0",
                "--image-size",
                "48x64",
                "--out",
                str(root / name),
            ],
        )
        assert res.exit_code == 0, res.output
        assert "transfer_cube" in res.output and "overall" in res.output
    return root / "zero", root / "expert"


def test_report_from_two_eval_dirs(two_evals, tmp_path):
    zero, expert = two_evals
    report = build_report([zero, expert], tmp_path / "report", baseline="zero")
    text = report.read_text()
    assert "| Task | zero | expert |" in text
    success_table, _, outcome_table = text.partition("## Task outcomes beside success")
    rows = {line.split("|")[1].strip(): line for line in success_table.splitlines() if line.startswith("|")}
    expert_rate = json.loads((expert / "eval_info.json").read_text())["overall"]["pc_success"]
    assert "`transfer_cube`" in rows
    lo, hi = wilson_interval(0, 2)
    assert f"0.0 [{100 * lo:.0f}–{100 * hi:.0f}] (0/2)" in rows["`transfer_cube`"]
    # transfer_cube's stage outcomes get their own table: the zero policy never reaches the cube
    reached = [line for line in outcome_table.splitlines() if "| reached_cube |" in line]
    assert len(reached) == 1 and "(0/2)" in reached[0] and "(2/2)" in reached[0]
    assert f"{expert_rate:.1f}" in rows["**Average success**"]
    assert f"{expert_rate - 0.0:+.2f}" in rows["Δ vs. zero (pp)"]
    assert "![success per task](success.png)" in text
    w, h = _png_size(tmp_path / "report" / "success.png")
    assert w > 100 and h > 100
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    assert data["expert"]["tasks"]["transfer_cube"]["n"] == 2
    floor = chance_floor("transfer_cube")
    assert data["zero"]["tasks"]["transfer_cube"]["chance_floor"]["n"] == floor["rollouts"]


def test_report_shows_the_chance_floor_beside_every_task(two_evals, tmp_path):
    text = build_report(list(two_evals), tmp_path / "report").read_text()
    assert "| Task | zero | expert | chance floor |" in text
    row = next(line for line in text.splitlines() if line.startswith("| `transfer_cube`"))
    floor = chance_floor("transfer_cube")
    lo, hi = wilson_interval(floor["successes"], floor["rollouts"])
    cell = f"[{100 * lo:.1f}–{100 * hi:.1f}] ({floor['successes']}/{floor['rollouts']})"
    assert row.rstrip(" |").endswith(cell) and floor_cell("transfer_cube").endswith(cell)
    assert "Chance floor:" in text
    assert floor_cell("no_such_task") == "n/a"


def test_report_cli_and_errors(two_evals, tmp_path):
    zero, expert = two_evals
    app = typer.Typer()
    app.command()(report_stage.command)
    res = CliRunner().invoke(
        app, [str(zero), str(expert), "--out", str(tmp_path / "r"), "--baseline", "expert"]
    )
    assert res.exit_code == 0, res.output
    assert "Δ vs. expert (pp)" in (tmp_path / "r" / "report.md").read_text()
    with pytest.raises(UserError, match="baseline"):
        build_report([zero, expert], tmp_path / "r2", baseline="nope")
    with pytest.raises(UserError, match="not an eval folder"):
        build_report([tmp_path], tmp_path / "r3")


def test_eval_cli_rejects_bad_options(tmp_path):
    app = typer.Typer()
    app.command()(eval_stage.command)
    res = CliRunner().invoke(app, ["--task", "transfer_cube", "--out", str(tmp_path / "x")])
    assert isinstance(res.exception, UserError) and "--run" in str(res.exception)
    res = CliRunner().invoke(
        app, ["--policy", "zero", "--task", "no_such_task", "--out", str(tmp_path / "y")]
    )
    assert isinstance(res.exception, UserError) and "unknown task(s) ['no_such_task']" in str(res.exception)
    with pytest.raises(UserError, match="exclusive"):
        run_eval(
            EvalConfig(
                out=str(tmp_path / "z"),
                tasks=["transfer_cube"],
                policy="zero",
                workers=2,
                scheduler="tcp://127.0.0.1:1",
            )
        )


def test_bold_only_where_the_intervals_separate():
    from pvi_pipeline.evaluation.report import EvalSummary, TaskResult, success_table

    def summary(label, k, n):
        return EvalSummary(label, None, "pvi", None, {"press_button": TaskResult(k, n, True)})

    close = success_table([summary("a", 2, 4), summary("b", 3, 4)], "a")  # 75 vs 50 at n = 4
    assert "**" not in close.splitlines()[2]
    clear = success_table([summary("a", 2, 50), summary("b", 45, 50)], "a")
    assert "**90.0**" in clear.splitlines()[2] and "**4.0**" not in clear


def test_loss_chart_continues_fine_tunes_after_their_base_and_labels_its_log_axis(tmp_path):
    from pvi_pipeline.evaluation.report import EvalSummary, loss_curves, loss_figure

    def run(name, steps, base=None):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"base": base or {"kind": "scratch"}}))
        rows = [{"step": s, "loss": 1.0 / s} for s in range(1, steps + 1)]
        (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        return d

    base = run("base", 300)
    tune = run("tune", 50, {"kind": "run", "path": str(base), "checkpoint_step": 300})
    evals = [EvalSummary("base", None, "base", base), EvalSummary("tune", None, "pvi", tune)]
    curves = loss_curves(evals)
    assert curves["base"][0][0] == 1 and curves["tune"][0][0] == 301 and curves["tune"][0][-1] == 350
    fig = loss_figure(curves)
    ax = fig.axes[0]
    lo, hi = ax.get_ylim()
    visible = [t for t in ax.get_yticks() if lo <= t <= hi]
    assert len(visible) >= 4  # 1-2-5 ticks over 1/350 .. 1, not only the decades
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert "0.01" in labels and "0.1" in labels


def _eval_cued_pick(root, policies, episodes):
    for name in policies:
        run_eval(
            EvalConfig(
                out=str(root / name), tasks=["cued_pick"], policy=name, episodes=episodes, videos=0,
                image_size=(48, 64), progress=False,
            )
        )  # fmt: skip


def test_memory_task_rows_show_the_current_frame_ceiling(tmp_path):
    from pvi_pipeline.sim import get_task

    _eval_cued_pick(tmp_path, ("zero", "jitter"), episodes=1)
    text = build_report([tmp_path / "zero", tmp_path / "jitter"], tmp_path / "report").read_text()
    assert "| Task | zero | jitter | chance floor | current-frame ceiling |" in text
    row = next(line for line in text.splitlines() if line.startswith("| `cued_pick`"))
    ceiling = get_task("cued_pick").current_frame_ceiling
    assert row.rstrip(" |").endswith(f"{floor_cell('cued_pick')} | {100 * ceiling:.0f}")
    # Beside success, the task's own outcome: a zero policy never goes for a cube, so never the cued one.
    outcome = next(line for line in text.splitlines() if line.startswith("| `cued_pick` | chose_cued_side"))
    assert outcome.startswith("| `cued_pick` | chose_cued_side | 0.0 [0–79] (0/1) |")
    assert outcome.rstrip(" |").endswith(f"| {100 * ceiling:.0f}")
    info = json.loads((tmp_path / "zero" / "eval_info.json").read_text())
    assert info["per_task"][0]["metrics"]["outcome_rates"]["chose_cued_side"]["of"] == 1
    assert info["per_episode"][0]["outcome"]["went_for"] is None


def test_outcomes_split_success_by_choice_and_count_the_cue_against_the_cube(tmp_path):
    """The expert goes for the cued cube and lifts it; a zero policy goes for none: the report
    shows success among the rollouts that chose the cued side, and each cue/cube combination."""
    _eval_cued_pick(tmp_path, ("expert", "zero"), episodes=2)
    text = build_report([tmp_path / "expert", tmp_path / "zero"], tmp_path / "report").read_text()
    given = next(line for line in text.splitlines() if line.startswith("| `cued_pick` | success where"))
    assert given == "| `cued_pick` | success where chose_cued_side | 100.0 [34–100] (2/2) | – | – |"
    for name, went_for in (("expert", None), ("zero", "none")):
        cues = [
            e["outcome"]["cue"]
            for e in json.loads((tmp_path / name / "eval_info.json").read_text())["per_episode"]
        ]
        line = next(line for line in text.splitlines() if line.startswith(f"- {name}, `cued_pick`: "))
        parts = line.split(": ", 1)[1].split("; ")
        assert sum(int(p.rsplit("×", 1)[1]) for p in parts) == 2
        for cue in cues:
            assert any(p.startswith(f"cue={cue} went_for={went_for or cue} ") for p in parts), line
    saved = json.loads((tmp_path / "report" / "report.json").read_text())
    assert saved["expert"]["success_where"]["cued_pick"]["chose_cued_side"] == {"successes": 2, "n": 2}
    assert saved["zero"]["success_where"]["cued_pick"]["chose_cued_side"] == {"successes": 0, "n": 0}
