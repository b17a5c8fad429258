"""cued_pick: the expert picks the cued cube, the wrong cube fails, sanity policies fail, and the
information argument: at the decision step the two cue sides look and measure the same."""

import numpy as np
import pytest

from pvi_pipeline.evaluation.policies import SANITY_POLICIES
from pvi_pipeline.evaluation.rollout import run_rollout
from pvi_pipeline.sim import get_task, make_env, make_expert, rollout_expert
from pvi_pipeline.sim.tasks.cued_pick import CUE_STEPS, DECIDE_STEP

TASK = "cued_pick"


@pytest.fixture(scope="module")
def env():
    return make_env(TASK, render=False)


@pytest.fixture(scope="module")
def expert(env):
    return make_expert(TASK, env)


def test_expert_picks_the_cued_cube(env, expert):
    sides = set()
    for seed in range(5):
        _, ok = rollout_expert(TASK, seed, env=env, expert=expert)
        assert ok, f"expert failed on seed {seed}"
        assert not env.task.wrong_touched
        sides.add(env.task.cue)
    assert sides == {"left", "right"}  # the 5 seeds cue both sides


def test_cue_is_not_in_the_environment_state(env):
    assert env.task.environment_state_names() == [
        f"cube_{side}.{c}" for side in ("left", "right") for c in ("x", "y", "z", "qw", "qx", "qy", "qz")
    ]


@pytest.mark.parametrize("seed", [0, 2])  # cue right, then left
def test_picking_the_wrong_cube_fails(env, expert, seed):
    task = env.task
    task.plan = lambda data: task.pick_plan(data, task.other)
    try:
        _, ok = rollout_expert(TASK, seed, env=env, expert=expert)
    finally:
        del task.plan  # back to the class's plan
    wrong = env.data.body(f"cube_{task.other}").xpos
    assert wrong[2] > 0.15, "the negative control should still lift the (wrong) cube"
    assert task.wrong_touched and not ok


def _flipped_env(image_size):
    """An env whose every episode has the same cube positions as the normal one, the cue flipped."""
    env = make_env(TASK, image_size=image_size, render=True)
    sample = env.task.sample_init

    def flipped(rng):
        init = sample(rng)
        return {**init, "cue": 1 - init["cue"]}

    env.task.sample_init = flipped
    return env


def test_decision_step_frames_and_state_do_not_show_the_cue():
    seed, size, look = 0, (48, 64), (20, CUE_STEPS, DECIDE_STEP)
    runs = []
    for env in (make_env(TASK, image_size=size, render=True), _flipped_env(size)):
        expert = make_expert(TASK, env)
        obs, seen, actions = env.reset(seed), {}, []
        for t in range(1, DECIDE_STEP + 1):
            actions.append(expert.act(obs))
            obs = env.step(actions[-1], render=t in look)
            if t in look:
                seen[t] = obs
        runs.append((env.task.cue, seen, np.stack(actions)))
        env.close()
    (cue_a, a, actions_a), (cue_b, b, actions_b) = runs
    assert {cue_a, cue_b} == {"left", "right"}
    np.testing.assert_array_equal(actions_a, actions_b)  # the expert waits the same way
    # While the lamp is lit, the frames differ ...
    assert any(not np.array_equal(a[20]["images"][v], b[20]["images"][v]) for v in a[20]["images"])
    # ... from the moment it goes dark to the decision step, nothing does.
    for t in (CUE_STEPS, DECIDE_STEP):
        assert set(a[t]["images"]) == set(b[t]["images"]) and len(a[t]["images"]) == 3
        for view in a[t]["images"]:
            np.testing.assert_array_equal(a[t]["images"][view], b[t]["images"][view])
        np.testing.assert_array_equal(a[t]["state"], b[t]["state"])
        np.testing.assert_array_equal(a[t]["environment_state"], b[t]["environment_state"])


@pytest.mark.parametrize("policy", ["zero", "jitter"])
def test_sanity_policies_fail(env, policy):
    spec, sanity = get_task(TASK), SANITY_POLICIES[policy]()
    wins = [s for s in (0, 1, 2) if run_rollout(env, sanity, spec, s, spec.max_steps).success]
    assert wins == [], f"{policy} 'solved' {TASK} on seeds {wins}"
