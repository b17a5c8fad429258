"""The experiment configs that docs/results.md cites: each one loads, plans, and names the run
folders the docs refer to, so the docs' commands resume the runs they report."""

from pathlib import Path

import pytest

from pvi_pipeline.stages.experiment import load_experiment, plan_experiment

DOCS_EXPERIMENTS = Path(__file__).resolve().parents[1] / "docs" / "experiments"
CONFIGS = sorted(DOCS_EXPERIMENTS.glob("*.json"))
# The --out root of docs/results.md's commands; run folder keys include it.
DOCS_OUT = Path("/work/exp3")


def _docs_plan(name: str):
    """The plan of docs/experiments/NAME.json under the docs' output root (planning only:
    nothing is written there)."""
    return plan_experiment(load_experiment(str(DOCS_EXPERIMENTS / f"{name}.json")), DOCS_OUT)


def _base_runs(plan) -> set[str]:
    return {s.output.name for s in plan.steps if s.argv[0] == "train" and "base" in s.argv}


def test_docs_has_experiment_configs():
    assert CONFIGS, f"no experiment configs in {DOCS_EXPERIMENTS}"


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_docs_config_loads_and_plans_every_row(path: Path, tmp_path: Path):
    cfg = load_experiment(str(path))
    assert cfg.name == path.stem
    names = [r.name for r in cfg.runs]
    assert len(names) == len(set(names))
    assert cfg.baseline in names
    plan = plan_experiment(cfg, tmp_path)
    assert set(plan.evals) == set(names)
    report = [s for s in plan.steps if s.argv[0] == "report"]
    assert len(report) == 1


def test_long_recipe_studies_share_the_base_and_the_headline_run():
    """§4's long-recipe tables name these folders under the docs' `--out /work/exp3` (folder
    keys include the output root); the window study re-trains the same ones. Planning only:
    nothing is written there."""
    plans = [
        _docs_plan(name) for name in ("cue-longbase-ft6000", "cue-longbase-frames", "cue-longbase-ft12000")
    ]
    bases = [_base_runs(p) for p in plans]
    assert bases[0] == bases[1] == bases[2] == {"base-a2d530cafc"}
    headline = [plans[0].evals["pvi-vjepa2-pos"], plans[1].evals["pvi-vjepa2-8f-pos"]]
    assert headline[0] == headline[1]
    assert headline[0].name == "pvi-cdce3ed1f5-2ef9b81e1a"
    assert plans[0].evals["pvi-vjepa2-2f-pos"] == plans[1].evals["pvi-vjepa2-2f-pos"]
    # The 12000-step row differs from the headline in its fine-tune length alone.
    assert plans[2].evals["pvi-vjepa2-pos"].name == "pvi-d233a218f2-2ef9b81e1a"


def test_press_then_pick_study_names_the_runs_results_reports():
    """§6's table names these folders under `--out /work/exp3`."""
    plan = _docs_plan("ptp-lowdim")
    assert _base_runs(plan) == {"base-027b0b82f9"}
    assert plan.evals["pvi-vjepa2-pos"].name == "pvi-75a9b50e42-b3cce530ab"
    assert plan.evals["none"].name == "none-78e354843c-b3cce530ab"
    # The window rows §6 adds (their caches differ in the frame count alone).
    assert plan.evals["pvi-vjepa2-4f-pos"].name == "pvi-cfdacd6302-b3cce530ab"
    assert plan.evals["pvi-vjepa2-16f-pos"].name == "pvi-d5b51613b2-b3cce530ab"


def test_cue_120_demos_names_the_runs_results_reports():
    """§4's 120-demo row names these folders under `--out /work/exp3`."""
    plan = _docs_plan("cue-120demos")
    assert plan.evals["pvi-vjepa2-pos"].name == "pvi-af02c12adc-2ef9b81e1a"
    assert plan.evals["none"].name == "none-6b2c44e5ad-2ef9b81e1a"


def test_vision_press_button_study_names_the_runs_results_reports():
    """§5's table names these folders under `--out /work/exp3`; §2's schedule table evaluates
    the same base by hand."""
    plan = _docs_plan("vision-press-button")
    assert _base_runs(plan) == {"base-20674f2d5d"}
    assert plan.evals["none"].name == "none-b786bdb358-3dd8c7b5b4"
    assert plan.evals["pvi-dinov2-pos"].name == "pvi-5717b8ef42-3dd8c7b5b4"
    assert plan.evals["pvi-vjepa2-pos"].name == "pvi-b32b230bc2-3dd8c7b5b4"
    # The window rows differ from the headline in their cache; all share the base.
    assert plan.evals["pvi-vjepa2-2f-pos"].name == "pvi-8abfa47142-3dd8c7b5b4"
    assert plan.evals["pvi-vjepa2-16f-pos"].name == "pvi-3e4d001c9a-3dd8c7b5b4"
