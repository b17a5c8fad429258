"""sim tasks: registry, strict success checks, scripted experts and bit-exact replay."""

import json

import mujoco
import numpy as np
import pytest

from pvi_pipeline.errors import UserError
from pvi_pipeline.sim import get_task, list_tasks, make_env, make_expert, replay, rollout_expert
from pvi_pipeline.sim.env import HOME_ACTION
from pvi_pipeline.sim.tasks import buttons
from pvi_pipeline.sim.tasks.base import HOLD_STEPS, Plan

TASKS = list_tasks()


def test_registry_lists_the_suite():
    for name in ("transfer_cube", "insertion", "press_button", "press_then_pick", "stack_cubes", "lift_bar"):
        assert name in TASKS
        spec = get_task(name)
        assert spec.name == name and spec.family and spec.instruction and 0 < spec.max_steps <= 300


def test_unknown_task_lists_known_ones():
    with pytest.raises(UserError, match="transfer_cube"):
        get_task("fold_laundry")


@pytest.fixture(scope="module")
def envs():
    return {name: make_env(name, render=False) for name in TASKS}


@pytest.mark.parametrize("task", TASKS)
def test_do_nothing_is_not_success(envs, task):
    env = envs[task]
    env.reset(0)
    for _ in range(env.max_steps):
        env.step(HOME_ACTION)
    assert not env.success()


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_and_replay_is_bit_exact(envs, task):
    env = envs[task]
    expert = make_expert(task, env)
    for seed in (0, 1):
        actions, ok = rollout_expert(task, seed, env=env, expert=expert)
        assert actions.shape == (env.max_steps, 14) and actions.dtype == np.float32
        assert ok, f"{task} expert failed on seed {seed}"
        qpos = env.data.qpos.copy()
        assert replay(env, seed, actions)
        np.testing.assert_array_equal(env.data.qpos, qpos)


def test_transfer_cube_outcome_says_how_far_the_right_arm_got(envs):
    env = envs["transfer_cube"]
    assert rollout_expert("transfer_cube", 0, env=env)[1]
    # through JSON, as eval records it (numpy bools would not serialize)
    assert json.loads(json.dumps(env.task.outcome())) == {"reached_cube": True, "lifted_cube": True}
    task = env.task
    original = task.plan
    task.plan = lambda data: Plan(left=original(data).left, right=[])  # the right arm stays home
    try:
        assert not rollout_expert("transfer_cube", 0, env=env)[1]
    finally:
        task.plan = original
    assert json.loads(json.dumps(task.outcome())) == {"reached_cube": False, "lifted_cube": False}


def test_press_then_pick_needs_the_press(envs):
    # Negative control of the memory task: the right arm lifts the cube but the left arm never
    # presses. The lift alone must be scored a failure.
    env = envs["press_then_pick"]
    expert = make_expert("press_then_pick", env)
    task = env.task
    original = task.plan
    task.plan = lambda data: Plan(left=[], right=original(data).right)
    try:
        _, ok = rollout_expert("press_then_pick", 0, env=env, expert=expert)
    finally:
        task.plan = original
    assert task.cube_lifted(env.data), "negative control should still lift the cube"
    assert task.pressed_at is None and not ok


def test_press_then_pick_button_springs_back(envs):
    env = envs["press_then_pick"]
    rollout_expert("press_then_pick", 0, env=env)
    assert env.task.pressed_at is not None
    assert buttons.depth(env.data, "button") < 0.002  # the end frame does not show the press


OTHER_ARM = {"left": "right", "right": "left"}


def _press_with(envs, seed: int, plan) -> bool:
    """Roll the press_button expert out with `plan(task, data)` instead of its own plan."""
    env = envs["press_button"]
    task = env.task
    task.plan = lambda data: plan(task, data)
    try:
        return rollout_expert("press_button", seed, env=env)[1]
    finally:
        del task.plan  # back to the class's plan


@pytest.mark.parametrize("seed", [0, 1])  # button on the left, then on the right
def test_press_button_expert_press_is_latched_for_the_instructed_arm(envs, seed):
    env = envs["press_button"]
    _, ok = rollout_expert("press_button", seed, env=env)
    side = "left" if env.data.body("button").xpos[0] < 0 else "right"
    assert ok and env.task.press.arm == side and env.task.press.pressed_at is not None
    assert env.task.outcome() == {"arm": side, "went_down": side, "chose_instructed_arm": True}


@pytest.mark.parametrize("seed", [0, 1])
def test_press_button_with_the_wrong_arm_is_not_success(envs, seed):
    ok = _press_with(envs, seed, lambda task, data: task.press_plan(data, OTHER_ARM[task.instructed_arm()]))
    env = envs["press_button"]
    assert buttons.depth(env.data, "button") >= buttons.PRESSED_DEPTH, "the wrong arm should still press"
    assert env.task.press.pressed_at is None and not ok
    wrong = OTHER_ARM[env.task.instructed_arm()]
    assert env.task.outcome()["went_down"] == wrong and env.task.outcome()["chose_instructed_arm"] is False


def test_press_button_with_both_arms_is_not_success(envs):
    def both(task, data):
        return Plan(left=task.press_plan(data, "left").left, right=task.press_plan(data, "right").right)

    ok = _press_with(envs, 0, both)
    assert buttons.depth(envs["press_button"].data, "button") >= buttons.PRESSED_DEPTH and not ok


def test_press_button_cap_pushed_in_without_fingers_is_not_success(envs):
    # The cap goes down with no finger on it (as a wrist or a slap would leave it); the expert's
    # fingers then land on a cap that is already in. Neither is a press by the instructed arm.
    env = envs["press_button"]
    expert = make_expert("press_button", env)
    obs = env.reset(0)
    env.data.joint("button_press").qpos[0] = -0.011
    mujoco.mj_forward(env.model, env.data)
    assert not env.success()
    for _ in range(env.max_steps):
        obs = env.step(expert.act(obs), render=False)
    assert buttons.depth(env.data, "button") >= buttons.PRESSED_DEPTH
    assert env.task.press.pressed_at is None and not env.success()


def test_end_state_must_hold_before_it_is_success(envs):
    env = envs["lift_bar"]
    expert = make_expert("lift_bar", env)
    obs, held = env.reset(0), []
    for _ in range(env.max_steps):
        obs = env.step(expert.act(obs), render=False)
        held.append((env.task.lifted(env.data), env.success()))
    first_lifted = next(i for i, (lifted, _) in enumerate(held) if lifted)
    first_success = next(i for i, (_, ok) in enumerate(held) if ok)
    assert first_success == first_lifted + HOLD_STEPS - 1


def test_diverged_physics_is_never_success(envs):
    env = envs["lift_bar"]
    assert rollout_expert("lift_bar", 0, env=env)[1]
    env.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number = 1  # MuJoCo reset the state mid-episode
    assert not env.success()


def test_expert_for_wrong_env_is_rejected(envs):
    with pytest.raises(ValueError, match="insertion"):
        make_expert("transfer_cube", envs["insertion"])


def test_rendered_replay_matches_unrendered(envs):
    actions, ok = rollout_expert("transfer_cube", 0, env=envs["transfer_cube"])
    qpos = envs["transfer_cube"].data.qpos.copy()
    rendered = make_env("transfer_cube", image_size=(32, 32), render=True)
    frames = []
    assert replay(rendered, 0, actions, on_step=lambda obs, action: frames.append(obs["images"]["cam_high"]))
    np.testing.assert_array_equal(rendered.data.qpos, qpos)
    assert len(frames) == len(actions)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_success_over_50_seeds(envs, task):
    env = envs[task]
    expert = make_expert(task, env)
    wins = sum(rollout_expert(task, seed, env=env, expert=expert)[1] for seed in range(50))
    assert wins >= 48, f"{task}: {wins}/50"
