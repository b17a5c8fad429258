"""Scripted experts: the same IK branch in every episode and smooth joint trajectories.

The wrist's forearm_roll and wrist_rotate are nearly collinear at home; an IK that rolls both by
~pi in opposite directions (sign random per episode) makes the demonstrations needlessly bimodal.
"""

import numpy as np
import pytest

from pvi_pipeline.sim import list_tasks, make_env, make_expert, rollout_expert
from pvi_pipeline.sim.scene import ARMS

# Action dims: left arm 0-5 (+ gripper 6), right arm 7-12 (+ gripper 13).
ROLL_DIMS = [3, 5, 10, 12]  # forearm_roll, wrist_rotate of each arm
ARM_DIMS = [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]
# |roll| bound: measured <= 1.27 rad over 50 seeds per task (flipped experts reach ~3.1).
ROLL_BOUND = {"default": 1.4, "transfer_cube": 1.9}  # transfer: left TCP rolls 90 deg (measured 1.74)
STEP_BOUND = 0.12  # rad per 20 ms step; measured <= 0.094 (flipped experts: 0.2-0.48)
FIRST_CHUNK = 16
FIRST_CHUNK_BOUND = 0.01  # rad; measured 0 (the TCPs turn in place first)
SEEDS_PER_TASK = 3


def active_arms(env, seed: int) -> tuple[str, ...]:
    env.reset(seed)
    plan = env.task.plan(env.data)
    return tuple(arm for arm in ARMS if plan.arm(arm))


@pytest.fixture(scope="module", params=list_tasks())
def task_rollouts(request):
    """(task, [reset state + actions float32[T+1, 14]] for 3 seeds that move the same arms)."""
    task = request.param
    env = make_env(task, render=False)
    expert = make_expert(task, env)
    arms = active_arms(env, 0)  # press_button: the button's side decides which arm moves
    seeds = [s for s in range(30) if active_arms(env, s) == arms][:SEEDS_PER_TASK]
    assert len(seeds) == SEEDS_PER_TASK
    trajectories = []
    for seed in seeds:
        start = env.reset(seed)["state"]
        actions, _ = rollout_expert(task, seed, env=env, expert=expert)
        trajectories.append(np.vstack([start, actions]))
    return task, trajectories


def test_wrist_rolls_stay_near_start(task_rollouts):
    task, trajectories = task_rollouts
    bound = ROLL_BOUND.get(task, ROLL_BOUND["default"])
    worst = max(float(np.abs(q[:, ROLL_DIMS]).max()) for q in trajectories)
    assert worst < bound, f"{task}: max |forearm_roll / wrist_rotate| {worst:.3f} rad >= {bound}"


def test_joint_steps_are_small(task_rollouts):
    task, trajectories = task_rollouts
    worst = max(float(np.abs(np.diff(q[:, ARM_DIMS], axis=0)).max()) for q in trajectories)
    assert worst < STEP_BOUND, f"{task}: max per-step joint change {worst:.3f} rad >= {STEP_BOUND}"


def test_first_chunk_is_the_same_across_seeds(task_rollouts):
    # Every episode starts from the same state, so the first actions must not pick a random branch.
    task, trajectories = task_rollouts
    chunks = np.stack([q[1 : 1 + FIRST_CHUNK, ARM_DIMS] for q in trajectories])
    spread = float(np.abs(chunks - chunks[0]).max())
    assert spread < FIRST_CHUNK_BOUND, f"{task}: first {FIRST_CHUNK} actions differ by {spread:.3f} rad"
