"""The whole pipeline through the experiment runner, as `quickstart` runs it, at toy scale.

The default suite runs a ~1-minute path (one short task, one demo, a few training steps, one
capped rollout per run); `-m slow` runs the real `quickstart` command at a reduced scale.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import zarr

from pvi_pipeline.schemas.experiment import ExperimentConfig
from pvi_pipeline.stages.experiment import plan_experiment, run_cli, run_plan
from pvi_pipeline.stages.quickstart import headline_table

TOY = {
    "name": "toy",
    "demos": {"tasks": ["press_button"], "episodes": 1, "seed": 0, "image_size": "48x64"},
    "extract": {"encoders": ["vjepa2-tiny"], "vlm": "vlm-tiny", "frames": 2, "anchor_stride": 5},
    # Low-dim base (proprio + object poses), as the quickstart trains it; the fine-tunes inherit it.
    "base": {"steps": 6, "batch_size": 4, "preset": "tiny", "env_state": True},
    "finetune": {"steps": 4, "batch_size": 4, "preset": "tiny"},
    "runs": [{"name": "none", "method": "none"}, {"name": "pvi", "method": "pvi", "aux": ["vjepa2"]}],
    "eval": {"episodes": 1, "max_steps": 24, "videos": 1, "workers": 1},
    "baseline": "none",
}


def _snapshot(plan) -> dict[str, object]:
    """What a re-run must leave unchanged: committed cache samples, checkpoints, rollouts."""
    snap: dict[str, object] = {}
    for step in plan.steps:
        out = step.output
        if step.argv[0] == "extract":
            snap[str(out)] = pq.read_table(out / "manifest.parquet").to_pylist()
        elif step.argv[0] == "train":
            snap[str(out)] = (out / "checkpoints" / "last").read_text()
        elif step.argv[0] == "eval":
            table = pq.read_table(out / "rollouts.parquet").drop(["time_s"])
            snap[str(out)] = table.to_pylist()
    return snap


def _check_artifacts(plan) -> None:
    for step in plan.steps:
        out = step.output
        if step.argv[0] == "demos":
            info = json.loads((out / "meta" / "info.json").read_text())
            assert info["codebase_version"] == "v3.0" and info["total_episodes"] >= 1
            assert list(out.glob("videos/*/chunk-*/*.mp4"))
        elif step.argv[0] == "extract":
            root = zarr.open_group(str(out), mode="r")
            assert root.attrs["fingerprint"]
            assert pq.read_table(out / "manifest.parquet").num_rows > 0
        elif step.argv[0] == "train":
            cfg = json.loads((out / "config.json").read_text())
            last = (out / "checkpoints" / "last").read_text().strip()
            assert (out / "checkpoints" / last / "model.safetensors").exists()
            assert (out / "metrics.jsonl").read_text().strip()
            assert cfg
        elif step.argv[0] == "eval":
            info = json.loads((out / "eval_info.json").read_text())
            assert "pc_success" in info["overall"]
            argv = step.argv
            tasks = argv[argv.index("--task") + 1].split(",")
            episodes = int(argv[argv.index("--episodes") + 1])
            assert pq.read_table(out / "rollouts.parquet").num_rows == episodes * len(tasks)
            assert list((out / "videos").glob("*/*.mp4"))
        elif step.argv[0] == "report":
            text = (out / "report.md").read_text()
            assert "press_button" in text and "pvi" in text
            assert list(out.glob("*.png"))


def test_toy_experiment_end_to_end_and_rerun_changes_nothing(tmp_path: Path):
    cfg = ExperimentConfig.model_validate(TOY)
    plan = plan_experiment(cfg, tmp_path)
    assert [s.argv[0] for s in plan.steps] == [
        "demos",
        "extract",
        "train",
        "train",
        "eval",
        "train",
        "eval",
        "report",
    ]
    assert "--env-state" in plan.steps[2].argv and "--env-state" not in plan.steps[3].argv
    run_plan(plan, cfg, tmp_path)
    _check_artifacts(plan)
    for step in plan.steps[2:4]:  # base and fine-tune both condition on the environment state
        head = json.loads((step.output / "config.json").read_text())["head"]
        assert head["env_state_dim"] == 3
    table = headline_table(plan.report / "report.json")
    assert "press_button" in table and "none" in table and ("(0/1)" in table or "(1/1)" in table)
    assert "chance floor press_button: 0/300" in table
    before = _snapshot(plan)
    run_plan(plan, cfg, tmp_path)  # the same command again: everything is already done
    assert _snapshot(plan) == before


@pytest.mark.slow
def test_quickstart_command_at_small_scale(tmp_path: Path):
    out = tmp_path / "qs"
    run_cli(["quickstart", "--out", str(out), "--scale", "0.1"])
    from pvi_pipeline.stages.experiment import load_experiment

    plan = plan_experiment(load_experiment("quickstart").scaled(0.1), out)
    _check_artifacts(plan)
    assert (out / "experiments" / "quickstart" / "report" / "report.md").exists()
