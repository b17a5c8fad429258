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
        assert env.task.outcome() == {"cue": env.task.cue, "went_for": env.task.cue, "chose_cued_side": True}
        sides.add(env.task.cue)
    assert sides == {"left", "right"}  # the 5 seeds cue both sides


def test_cue_is_not_in_the_environment_state(env):
    assert env.task.environment_state_names() == [
        f"cube_{side}.{c}" for side in ("left", "right") for c in ("x", "y", "z", "qw", "qx", "qy", "qz")
    ]


@pytest.mark.parametrize("seed", [0, 1])  # cue left, then right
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
    assert task.outcome()["went_for"] == task.other and task.outcome()["chose_cued_side"] is False


def test_seed_pairs_share_the_layout_with_opposite_cues(env):
    for k in (0, 7, 2**29):
        a, b = env.task.init_for_seed(2 * k), env.task.init_for_seed(2 * k + 1)
        assert (int(a["cue"][0]), int(b["cue"][0])) == (0, 1)
        for body in env.task.env_bodies:
            np.testing.assert_array_equal(a[body], b[body])
    other = env.task.init_for_seed(2)
    assert not np.array_equal(other["cube_left"], env.task.init_for_seed(0)["cube_left"])


def test_decision_step_frames_and_state_do_not_show_the_cue():
    size, look = (48, 64), (20, CUE_STEPS, DECIDE_STEP)
    runs = []
    for seed in (0, 1):  # one layout, both cues
        env = make_env(TASK, image_size=size, render=True)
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
