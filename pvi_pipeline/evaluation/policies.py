"""The policy protocol of the eval loop, and the sanity policies (expert, zero, random).

Every policy, trained or not, goes through the same `rollout.run_rollout` loop:
`reset(env, task, seed)` once per rollout, then `act(obs) -> float32[14]` once per env step.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from pvi_pipeline.schemas.keys import ACTION_DIM


class EvalPolicy(Protocol):
    name: str
    needs_images: bool  # False lets the env skip rendering (sanity policies without videos)

    def reset(self, env, task, seed: int) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...

    # Optional: `wants_frame(t) -> bool`, False for a step whose frame the policy will never
    # read; `run_rollout` then does not render it (see `RunPolicy.wants_frame`).


class ExpertPolicy:
    """The scripted IK expert of the task (`pvi_pipeline.sim.make_expert`)."""

    name = "expert"
    needs_images = False

    def __init__(self):
        self._expert = None

    def reset(self, env, task, seed: int) -> None:
        from pvi_pipeline.sim import make_expert

        # One expert per env: it re-plans by itself when the env starts a new episode.
        if self._expert is None or self._expert.env is not env:
            self._expert = make_expert(task.name, env)

    def act(self, obs: dict) -> np.ndarray:
        return np.asarray(self._expert.act(obs), dtype=np.float32)


class ZeroPolicy:
    """All joint targets 0 (arms straight up, grippers closed): never solves a task."""

    name = "zero"
    needs_images = False

    def reset(self, env, task, seed: int) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.zeros(ACTION_DIM, dtype=np.float32)


class RandomPolicy:
    """Uniform joint targets in [-1, 1] rad, grippers in [0, 1]; seeded by the rollout seed."""

    name = "random"
    needs_images = False

    def reset(self, env, task, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def act(self, obs: dict) -> np.ndarray:
        action = self._rng.uniform(-1.0, 1.0, ACTION_DIM).astype(np.float32)
        action[[6, 13]] = (action[[6, 13]] + 1.0) / 2.0  # grippers: 0 closed .. 1 open
        return action


SANITY_POLICIES = {"expert": ExpertPolicy, "zero": ZeroPolicy, "random": RandomPolicy}
