"""The experiment planner: studies share artifacts, every step is a real CLI command."""

from pathlib import Path

import pytest

from pvi_pipeline.errors import UserError
from pvi_pipeline.stages.experiment import builtin_experiments, load_experiment, plan_experiment

STUDIES = ["injection", "encoders", "frames", "stabilization", "multitask", "quickstart"]


def test_every_study_is_built_in_and_valid():
    known = builtin_experiments()
    for name in STUDIES:
        assert name in known
        cfg = load_experiment(name)
        assert cfg.name == name
        assert cfg.baseline in {r.name for r in cfg.runs}


def test_studies_share_dataset_cache_and_base_run(tmp_path: Path):
    inj = plan_experiment(load_experiment("injection"), tmp_path)
    enc = plan_experiment(load_experiment("encoders"), tmp_path)
    outputs = lambda plan, cmd: {s.output for s in plan.steps if s.argv[0] == cmd}  # noqa: E731
    assert outputs(inj, "demos") == outputs(enc, "demos")
    assert outputs(inj, "extract") == outputs(enc, "extract")
    base = lambda plan: {s.output for s in plan.steps if "base" in s.argv}  # noqa: E731
    assert base(inj) == base(enc) and len(base(inj)) == 1
    # The same fine-tune (none, and pvi on vjepa2) is the same run folder in both studies.
    assert inj.evals["none"] == enc.evals["none"]
    assert inj.evals["pvi"] == enc.evals["pvi-vjepa2"]


def test_each_artifact_is_planned_once_and_in_dependency_order(tmp_path: Path):
    plan = plan_experiment(load_experiment("frames"), tmp_path)
    outs = [s.output for s in plan.steps]
    assert len(outs) == len(set(outs))
    # frames 2/4/16 need their own caches; 8 frames is the shared one: 4 caches, 1 base run.
    assert sum(s.argv[0] == "extract" for s in plan.steps) == 4
    assert sum("base" in s.argv for s in plan.steps) == 1
    produced: set[str] = set()
    for step in plan.steps:
        for flag in ("--dataset", "--cache", "--init", "--run"):
            if flag in step.argv:
                assert step.argv[step.argv.index(flag) + 1] in produced, (step.title, flag)
        produced.add(str(step.output))
    assert plan.steps[-1].argv[0] == "report"


def test_scale_multiplies_episodes_steps_and_rollouts():
    cfg = load_experiment("quickstart")
    half = cfg.scaled(0.5)
    assert half.demos.episodes == round(cfg.demos.episodes * 0.5)
    assert half.base.steps == round(cfg.base.steps * 0.5)
    assert half.eval.episodes == round(cfg.eval.episodes * 0.5)
    assert cfg.scaled(0.001).demos.episodes == 1


def test_unknown_study_names_the_known_ones():
    with pytest.raises(UserError, match="injection"):
        load_experiment("no-such-study")


def test_config_file_errors_name_the_file(tmp_path: Path):
    bad = tmp_path / "bad.json"
    bad.write_text(
        '{"name": "x", "demos": {"tasks": ["a"]}, "runs": [{"name": "a", "method": "none"}, {"name": "a", "method": "pvi"}]}'
    )
    with pytest.raises(UserError, match="(?s)bad.json.*unique"):
        load_experiment(str(bad))


def test_changed_task_records_new_demos_and_later_fields_keep_old_names(tmp_path: Path):
    from pvi_pipeline.sim import get_task

    cue = load_experiment("cue")
    assert get_task("cued_pick").revision > 0 and get_task("press_button").revision == 0
    datasets = lambda plan: [s.output.name for s in plan.steps if s.argv[0] == "demos"]  # noqa: E731
    assert datasets(plan_experiment(cue, tmp_path)) != [f"demos-{cue.demos.key()}"]
    inj = load_experiment("injection")  # press_then_pick + press_button: revision 0
    assert datasets(plan_experiment(inj, tmp_path)) == [f"demos-{inj.demos.key()}"]
    # A field added later stays out of the key at its default, and acts when set.
    run = next(r for r in cue.runs if r.name == "pvi-vjepa2")
    assert run.key_settings() == run.model_dump(mode="json", exclude={"aux_positions"})
    pos = run.model_copy(update={"aux_positions": True})
    # unset, a run trains with train's default (on for the aux methods) and is keyed like `pos`
    default = run.model_copy(update={"aux_positions": None})
    assert default.positions and default.key_settings() == pos.key_settings()
    none = next(r for r in cue.runs if r.name == "none")
    assert none.aux_positions is None and not none.positions and "aux_positions" not in none.key_settings()
    with pytest.raises(ValueError, match="aux_positions needs a method with an aux projector"):
        type(none).model_validate(none.model_dump() | {"aux_positions": True})
    ens = cue.eval  # the cue study ensembles its chunks
    unensembled = ens.model_copy(update={"temporal_ensemble": None})
    assert "temporal_ensemble" not in unensembled.key_settings() and ens.key() != unensembled.key()
    plan = plan_experiment(cue.model_copy(update={"runs": [run, pos], "eval": ens}), tmp_path)
    trains = [s for s in plan.steps if s.argv[0] == "train" and "--aux" in s.argv]
    assert ["--aux-positions" in s.argv for s in trains] == [False, True]
    assert ["--plain-projector" in s.argv for s in trains] == [True, False]
    assert trains[0].output != trains[1].output
    evals = [s for s in plan.steps if s.argv[0] == "eval"]
    assert all(s.argv[s.argv.index("--temporal-ensemble") + 1] == "0.01" for s in evals)
    # An eval block without execution fields keeps the setting its folders were keyed with (8
    # steps as predicted), not `eval`'s later default, so earlier studies resume unchanged.
    plan = plan_experiment(cue.model_copy(update={"runs": [run], "eval": unensembled.model_copy(
        update={"action_steps": None})}), tmp_path)  # fmt: skip
    (ev,) = [s for s in plan.steps if s.argv[0] == "eval"]
    assert ev.argv[ev.argv.index("--action-steps") + 1 :][:3] == ["8", "--temporal-ensemble", "off"]


def test_finetune_focus_reaches_train_and_its_key(tmp_path: Path):
    cue = load_experiment("cue")
    assert cue.finetune.focus_frames == (84, 112)  # the recipe that made the branch use the cue
    plain = cue.finetune.model_copy(update={"focus_frames": None, "focus_repeat": 4})
    assert plain.key_settings().keys().isdisjoint({"focus_frames", "focus_repeat"})
    assert plain.key() != cue.finetune.key()
    plan = plan_experiment(cue, tmp_path)
    trains = [s for s in plan.steps if s.argv[0] == "train"]
    base, tunes = trains[0], trains[1:]
    assert "--focus-frames" not in base.argv  # the base run keeps its own settings (and folder)
    unfocused = plan_experiment(cue.model_copy(update={"finetune": plain}), tmp_path)
    assert base.output == next(s for s in unfocused.steps if s.argv[0] == "train").output
    for step in tunes:
        i = step.argv.index("--focus-frames")
        assert step.argv[i + 1 : i + 4] == ["84:112", "--focus-repeat", "8"]


def test_a_run_seed_reaches_train_and_shares_the_folder_of_that_finetune_seed(tmp_path: Path):
    cue = load_experiment("cue")
    row = cue.runs[0]
    seeded = cue.model_copy(update={"runs": [row, row.model_copy(update={"name": "seed1", "seed": 1})]})
    plan = plan_experiment(seeded, tmp_path)
    trains = {s.title: s for s in plan.steps if s.argv[0] == "train"}
    seed_of = lambda step: step.argv[step.argv.index("--seed") + 1]  # noqa: E731
    assert seed_of(trains[f"train {row.name}"]) == "0"
    assert seed_of(trains["train seed1"]) == "1"
    # The same run as an experiment whose fine-tunes all use seed 1: it resumes, not retrains.
    finetune1 = cue.finetune.model_copy(update={"seed": 1})
    other = plan_experiment(cue.model_copy(update={"finetune": finetune1, "runs": [row]}), tmp_path)
    assert (
        trains["train seed1"].output == next(s for s in other.steps if s.title == f"train {row.name}").output
    )
    assert trains["train seed1"].output != trains[f"train {row.name}"].output


def test_base_head_settings_reach_the_base_train_only(tmp_path: Path):
    from pvi_pipeline.schemas.experiment import ExperimentConfig

    quick = load_experiment("quickstart")
    assert (
        quick.base.key_settings().keys().isdisjoint({"vl_positions", "estimate_env_state", "env_estimator"})
    )
    base = quick.base.model_copy(
        update={"vl_positions": True, "estimate_env_state": True, "env_estimator": "flat"}
    )
    plan = plan_experiment(quick.model_copy(update={"base": base}), tmp_path)
    trains = [s for s in plan.steps if s.argv[0] == "train"]
    bases = [s for s in trains if s.argv[s.argv.index("--method") + 1] == "base"]
    assert bases and all("--vl-positions" in s.argv and "--estimate-env-state" in s.argv for s in bases)
    assert all(s.argv[s.argv.index("--env-estimator") + 1] == "flat" for s in bases)
    assert not any(
        "--vl-positions" in s.argv or "--env-estimator" in s.argv for s in trains if s not in bases
    )
    assert base.key() != quick.base.key()
    bad = quick.model_dump() | {"finetune": quick.finetune.model_dump() | {"vl_positions": True}}
    with pytest.raises(ValueError, match="finetune.vl_positions: it shapes the base run's head"):
        ExperimentConfig.model_validate(bad)
    flat_alone = quick.model_dump() | {"base": quick.base.model_dump() | {"env_estimator": "flat"}}
    with pytest.raises(ValueError, match="env_estimator 'flat' needs estimate_env_state and vl_positions"):
        ExperimentConfig.model_validate(flat_alone)


def test_train_steps_run_on_the_chosen_device_without_changing_their_keys(tmp_path: Path):
    """train's default device is cpu: the planner passes --train-device to every train step at
    run time, and the artifacts' folders (keys) do not depend on it."""
    from pvi_pipeline.stages.experiment import _argv_now

    cfg = load_experiment("quickstart")
    plan = plan_experiment(cfg, tmp_path)
    trains = [s for s in plan.steps if s.argv[0] == "train"]
    assert trains and all("--device" not in s.argv for s in trains)
    for step in trains:
        argv = _argv_now(step, "cuda:1")
        assert argv[argv.index("--device") + 1] == "cuda:1"
        assert _argv_now(step)[_argv_now(step).index("--device") + 1] == "cpu"
    others = [s for s in plan.steps if s.argv[0] != "train"]
    assert all(_argv_now(s, "cuda") == s.argv for s in others)
    assert [s.output for s in plan_experiment(cfg, tmp_path).steps] == [s.output for s in plan.steps]
