"""Eval building blocks that need no sim: Wilson intervals, seeds, rollout parts, eval_info, config."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation import rollouts as rio
from pvi_pipeline.evaluation.config import EvalConfig, resolve_execution, save_or_check_config
from pvi_pipeline.evaluation.eval_info import build_eval_info
from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE, check_disjoint, demo_seeds_of_dataset, rollout_seeds
from pvi_pipeline.evaluation.wilson import wilson_interval


def test_wilson_matches_closed_form_and_edges():
    # Reference values: Wilson 95% for 5/10 is (0.2366, 0.7634); for 0/10 it is (0, 0.2775).
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-4) and hi == pytest.approx(0.76341, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.27753, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    # More trials at the same rate -> a narrower interval; a higher confidence -> a wider one.
    assert (lambda a, b: a[1] - a[0] > b[1] - b[0])(wilson_interval(5, 10), wilson_interval(50, 100))
    assert (lambda a, b: a[1] - a[0] > b[1] - b[0])(wilson_interval(5, 10, 0.99), wilson_interval(5, 10))
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_rollout_seeds_are_disjoint_from_demo_seeds(tmp_path):
    seeds = rollout_seeds(3, 5)
    assert seeds == [EVAL_SEED_BASE + 3 + i for i in range(5)]
    assert min(seeds) >= EVAL_SEED_BASE
    check_disjoint(seeds, set(range(1000)))
    with pytest.raises(UserError, match="training demos"):
        check_disjoint(seeds, {seeds[2]})
    # Seeds recorded by a demos stage: info.json list and a per-episode parquet column.
    (tmp_path / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (tmp_path / "meta" / "info.json").write_text(json.dumps({"demo_seeds": [1, 2]}))
    pq.write_table(
        pa.table({"episode_index": [0, 1], "seed": [7, 9]}),
        tmp_path / "meta" / "episodes" / "chunk-000" / "file-000.parquet",
    )
    (tmp_path / "meta" / "pvi_seeds.json").write_text(
        json.dumps({"episodes": [{"episode_index": 0, "seed": 11}]})
    )
    assert demo_seeds_of_dataset(tmp_path) == {1, 2, 7, 9, 11}
    assert demo_seeds_of_dataset(tmp_path / "missing") == set()


def _record(task, ix, success, video=""):
    return rio.RolloutRecord(
        task=task,
        episode_ix=ix,
        seed=EVAL_SEED_BASE + ix,
        success=success,
        steps=10 + ix,
        time_s=0.5,
        in_training_tasks=task != "b",
        policy="p",
        video=video,
    )


def test_parts_commit_resume_and_merge_order(tmp_path):
    for task, ix, ok in [("b", 1, False), ("a", 1, True), ("b", 0, True), ("a", 0, False)]:
        rio.write_part(tmp_path, _record(task, ix, ok))
    # A torn write (temp file of a killed worker) is not a finished rollout.
    (tmp_path / rio.PARTS_DIR / ".a__000002.parquet.xyz.tmp").write_bytes(b"garbage")
    assert rio.finished_rollouts(tmp_path) == {("a", 0), ("a", 1), ("b", 0), ("b", 1)}
    table = rio.merge_rollouts(tmp_path, ["b", "a"])
    assert list(zip(table["task"].to_pylist(), table["episode_ix"].to_pylist(), strict=True)) == [
        ("b", 0),
        ("b", 1),
        ("a", 0),
        ("a", 1),
    ]
    assert rio.read_rollouts(tmp_path).equals(table)
    kept = rio.merge_rollouts(tmp_path, ["a", "b"], keep={("a", 0), ("b", 0)})
    assert kept.num_rows == 2
    with pytest.raises(UserError, match="task name"):
        rio.write_part(tmp_path, _record("a/b", 0, True))


def test_eval_info_has_lerobot_shape():
    rows = [
        _record("a", 0, True, "videos/g_a/eval_episode_0.mp4"),
        _record("a", 1, False),
        _record("b", 0, True),
        _record("b", 1, True),
    ]
    from dataclasses import asdict

    table = pa.Table.from_pylist([asdict(r) for r in rows], schema=rio.SCHEMA)
    info = build_eval_info(table, {"a": "g1", "b": "g2"}, eval_s=4.0)
    assert set(info) >= {"per_episode", "aggregated", "per_task", "per_group", "overall"}
    assert [e["success"] for e in info["per_episode"]] == [True, False, True, True]
    assert set(info["per_episode"][0]) >= {"episode_ix", "sum_reward", "max_reward", "success", "seed"}
    per_task = {t["task_id"]: t for t in info["per_task"]}
    assert per_task["a"]["task_group"] == "g1" and per_task["a"]["metrics"]["pc_success"] == 50.0
    assert per_task["a"]["metrics"]["successes"] == [True, False]
    assert per_task["b"]["metrics"]["in_training_tasks"] is False
    assert info["per_group"]["g2"]["pc_success"] == 100.0
    assert info["overall"]["pc_success"] == 75.0 and info["overall"]["n_episodes"] == 4
    assert info["overall"]["eval_ep_s"] == 1.0
    assert info["overall"]["video_paths"] == ["videos/g_a/eval_episode_0.mp4"]
    lo, hi = info["overall"]["pc_success_ci95"]
    assert lo < 75.0 < hi
    json.dumps(info)  # serializable


def test_boolean_outcomes_become_rates_and_old_parts_read_without_them(tmp_path):
    from dataclasses import asdict, replace

    outcomes = [
        {"cue": "left", "went_for": w, "chose_cued_side": w == "left"}
        for w in ("left", "right", "left", None)
    ]
    rows = [replace(_record("a", i, False), outcome=json.dumps(o)) for i, o in enumerate(outcomes)]
    rows.append(_record("b", 0, True))  # a task without outcomes
    info = build_eval_info(pa.Table.from_pylist([asdict(r) for r in rows], schema=rio.SCHEMA), {}, 1.0)
    per_task = {t["task_id"]: t["metrics"] for t in info["per_task"]}
    rate = per_task["a"]["outcome_rates"]
    assert list(rate) == ["chose_cued_side"]  # the strings are not rates
    assert (rate["chose_cued_side"]["n"], rate["chose_cued_side"]["of"], rate["chose_cued_side"]["pc"]) == (
        2,
        4,
        50.0,
    )
    assert rate["chose_cued_side"]["ci95"] == pytest.approx([100 * x for x in wilson_interval(2, 4)])
    assert per_task["b"]["outcome_rates"] == {} and info["per_episode"][1]["outcome"]["went_for"] == "right"
    # A part written before the outcome column existed still reads (outcome "").
    old = pa.Table.from_pylist([asdict(_record("a", 9, True))]).drop_columns(["outcome"])
    (tmp_path / rio.PARTS_DIR).mkdir()
    pq.write_table(old, tmp_path / rio.PARTS_DIR / "a__000009.parquet")
    assert rio.read_parts(tmp_path)[0].outcome == ""


def test_config_validation_and_resume_guard(tmp_path):
    with pytest.raises(ValueError, match="--run"):
        EvalConfig(out=str(tmp_path), tasks=["t"])
    with pytest.raises(ValueError, match="exclusive"):
        EvalConfig(out=str(tmp_path), tasks=["t"], run="r", policy="zero")
    cfg = EvalConfig(out=str(tmp_path), tasks=["t"], policy="zero", episodes=2)
    save_or_check_config(cfg, {"label": "zero"})
    # Execution-only settings may change on resume (more episodes, more workers) ...
    save_or_check_config(cfg.model_copy(update={"workers": 2, "episodes": 5}), {"label": "zero"})
    # ... settings that change results may not.
    with pytest.raises(UserError, match="seed.*use another --out"):
        save_or_check_config(cfg.model_copy(update={"seed": 1}), {"label": "zero"})
    # A folder evaluated under another chunk execution names the flags that continue it.
    with pytest.raises(UserError, match="pass --action-steps 8 --temporal-ensemble off"):
        save_or_check_config(cfg.model_copy(update={"action_steps": 4}), {"label": "zero"})


def test_cli_task_forms_and_option_errors(tmp_path):
    """`--task` repeats and comma-separates (as in demos); option errors name the problem without
    pydantic's "Value error," prefix."""
    import json

    from typer.testing import CliRunner

    from pvi_pipeline.cli import app

    out = tmp_path / "ev"
    args = ["eval", "--policy", "zero", "--task", "press_button", "--task", "transfer_cube,press_button",
            "--episodes", "1", "--max-steps", "2", "--videos", "0", "--out", str(out)]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    saved = json.loads((out / "eval_config.json").read_text())["config"]
    assert saved["tasks"] == ["press_button", "transfer_cube"]
    # A sanity policy executes chunks as predicted: the setting its chance floor was measured at.
    assert (saved["action_steps"], saved["temporal_ensemble"]) == (8, None)

    res = CliRunner().invoke(
        app, ["eval", "--policy", "zero", "--run", "r", "--task", "press_button", "--out", "x"]
    )
    assert isinstance(res.exception, UserError)
    assert str(res.exception) == "eval: --run and --policy zero are exclusive"


def test_start_of_run_summary_names_seeds_floor_and_work(tmp_path):
    from pvi_pipeline.evaluation.runner import resolve
    from pvi_pipeline.evaluation.summary import eval_summary
    from pvi_pipeline.sim.floors import chance_floor, format_floor

    cfg = EvalConfig(
        out=str(tmp_path / "ev"), tasks=["press_button", "cued_pick"], policy="jitter", episodes=5, seed=7
    )
    text = eval_summary(cfg, resolve(cfg), to_run=3, already_done=7)
    assert f"seeds {EVAL_SEED_BASE + 7}..{EVAL_SEED_BASE + 11}" in text
    for task in cfg.tasks:
        assert f"{task} {format_floor(chance_floor(task))}" in text
    assert "3 to run, 7 already done" in text and "sanity policy jitter" in text


def test_execution_defaults_ensemble_a_run_and_nothing_else():
    # A run evaluated in-process gets ACT's averaging with 4-step chunks (the measured best) ...
    assert resolve_execution(ensembles=True, action_steps=None, temporal_ensemble=None) == (4, 0.01)
    assert resolve_execution(ensembles=True, action_steps=1, temporal_ensemble="0") == (1, 0.0)
    # ... 'off' executes chunks as predicted, 8 of them unless told otherwise ...
    assert resolve_execution(ensembles=True, action_steps=None, temporal_ensemble="OFF") == (8, None)
    assert resolve_execution(ensembles=True, action_steps=16, temporal_ensemble="off") == (16, None)
    # ... and sanity policies / a server cannot average, so they keep 8 steps.
    assert resolve_execution(ensembles=False, action_steps=None, temporal_ensemble=None) == (8, None)
    with pytest.raises(UserError, match="--temporal-ensemble 'fast'.*'off'"):
        resolve_execution(ensembles=True, action_steps=None, temporal_ensemble="fast")


def test_eval_refuses_ensembling_a_sanity_policy(tmp_path):
    from typer.testing import CliRunner

    from pvi_pipeline.cli import app

    args = ["eval", "--policy", "zero", "--task", "press_button", "--temporal-ensemble", "0.01",
            "--out", str(tmp_path / "ev")]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert isinstance(res.exception, UserError)
    assert "--temporal-ensemble applies to a run evaluated in-process" in str(res.exception)
    assert not (tmp_path / "ev").exists()
