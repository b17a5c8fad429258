"""Chance floors: the jitter sanity policy, sanity policies failing where the old checks let
them "succeed", the measured floor JSON and where it is shown (`pvi-pipeline tasks`, report)."""

import numpy as np
import pytest
from typer.testing import CliRunner

from pvi_pipeline.cli import app
from pvi_pipeline.evaluation.config import EvalConfig
from pvi_pipeline.evaluation.policies import SANITY_POLICIES, JitterPolicy
from pvi_pipeline.evaluation.rollout import run_rollout
from pvi_pipeline.evaluation.wilson import wilson_interval
from pvi_pipeline.sim import get_task, list_tasks, make_env
from pvi_pipeline.sim.env import HOME_ACTION
from pvi_pipeline.sim.floors import FLOOR_POLICIES, chance_floor, chance_floors, format_floor

# 5 fixed seeds per (task, policy). The press_button random/jitter seeds and transfer_cube jitter
# seed 85 are ones where the policy scored a "success" under the old effect-only checks (a slap
# that dipped the cap; a cube flung into one left finger).
FIXED_SEEDS = {
    ("press_button", "random"): (2, 5, 8, 10, 15),
    ("press_button", "jitter"): (14, 27, 33, 41, 60),
    ("press_button", "zero"): (0, 1, 2, 3, 4),
    ("transfer_cube", "jitter"): (85, 0, 1, 2, 3),
    ("transfer_cube", "random"): (0, 1, 2, 3, 4),
    ("transfer_cube", "zero"): (0, 1, 2, 3, 4),
}


def test_jitter_is_a_sanity_policy_the_eval_accepts(tmp_path):
    assert SANITY_POLICIES["jitter"] is JitterPolicy and not JitterPolicy.needs_images
    assert EvalConfig(out=str(tmp_path), tasks=["press_button"], policy="jitter").policy_name == "jitter"


def _jitter_actions(seed: int, steps: int = 200) -> np.ndarray:
    policy = JitterPolicy()
    policy.reset(None, None, seed)
    return np.stack([policy.act({}) for _ in range(steps)])


def test_jitter_holds_random_targets_for_5_to_25_steps():
    actions = _jitter_actions(0)
    assert actions.shape == (200, 14) and actions.dtype == np.float32
    jumps = np.flatnonzero(np.any(np.diff(actions, axis=0) != 0, axis=1)) + 1
    holds = np.diff(np.concatenate([[0], jumps]))
    assert len(holds) >= 7 and holds.min() >= 5 and holds.max() <= 25
    grippers = actions[:, [6, 13]]
    assert grippers.min() >= 0.0 and grippers.max() <= 1.0
    joints = np.delete(actions, [6, 13], axis=1) - np.delete(HOME_ACTION, [6, 13])
    assert 0.2 < joints.std() < 0.6  # jerky but around home, not uniform over the joint range


def test_jitter_is_seeded_by_the_rollout_seed():
    np.testing.assert_array_equal(_jitter_actions(3), _jitter_actions(3))
    assert not np.array_equal(_jitter_actions(3), _jitter_actions(4))


@pytest.fixture(scope="module")
def envs():
    return {name: make_env(name, render=False) for name in ("press_button", "transfer_cube")}


@pytest.mark.parametrize(("task", "policy"), list(FIXED_SEEDS))
def test_sanity_policies_fail_on_fixed_seeds(envs, task, policy):
    spec, env = get_task(task), envs[task]
    sanity = SANITY_POLICIES[policy]()
    wins = [s for s in FIXED_SEEDS[task, policy] if run_rollout(env, sanity, spec, s, spec.max_steps).success]
    assert wins == [], f"{policy} 'solved' {task} on seeds {wins}"


def test_floor_json_covers_every_task_with_its_wilson_bound():
    floors = chance_floors()
    assert set(floors) == set(list_tasks())
    for task, entry in floors.items():
        per_policy = entry["policies"]
        assert set(per_policy) == set(FLOOR_POLICIES)
        assert all(
            p["rollouts"] >= 100 and p["successes"] == len(p["success_seeds"]) for p in per_policy.values()
        )
        assert entry["successes"] == sum(p["successes"] for p in per_policy.values())
        assert entry["rollouts"] == sum(p["rollouts"] for p in per_policy.values())
        assert entry["wilson95_upper"] == pytest.approx(
            wilson_interval(entry["successes"], entry["rollouts"])[1]
        )
        assert all(p["successes"] <= 2 for p in per_policy.values()), f"{task}: {per_policy}"


def test_format_floor():
    assert format_floor(None) == "n/a"
    assert chance_floor("no_such_task") is None
    entry = {"successes": 0, "rollouts": 300, "wilson95_upper": wilson_interval(0, 300)[1]}
    assert format_floor(entry) == "0/300 (<=1.3 %)"


def test_tasks_command_shows_the_floor():
    result = CliRunner().invoke(app, ["tasks"])
    assert result.exit_code == 0, result.output
    assert "chance floor" in result.output
    lines = {line.split()[0]: line for line in result.output.splitlines() if line.strip()}
    for task in list_tasks():
        assert format_floor(chance_floor(task)) in lines[task]


def test_tasks_command_shows_the_current_frame_ceiling_of_memory_tasks():
    result = CliRunner().invoke(app, ["tasks"])
    lines = {line.split()[0]: line for line in result.output.splitlines() if line.strip()}
    assert "current-frame ceiling" in lines["name"]
    assert "  50%  " in lines["cued_pick"]  # the side is a guess at the decision step
    assert "  -  " in lines["press_button"]  # the current frame suffices
