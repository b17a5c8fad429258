"""The policy protocol of the eval loop, and the sanity policies (expert, zero, random, jitter).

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


class JitterPolicy:
    """Jerky random joint targets: hold HOME_ACTION + Gaussian noise (grippers uniform in [0, 1])
    for a random 5-25 steps, then jump to a new one. Reaches much more of the workspace near the
    objects than `random`, so it is the harder chance floor; seeded by the rollout seed."""

    name = "jitter"
    needs_images = False
    noise_rad = 0.4
    hold_steps = (5, 25)

    def reset(self, env, task, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._left = 0  # steps the current target is still held

    def act(self, obs: dict) -> np.ndarray:
        if self._left == 0:
            self._target = self._new_target()
            self._left = int(self._rng.integers(self.hold_steps[0], self.hold_steps[1] + 1))
        self._left -= 1
        return self._target.copy()

    def _new_target(self) -> np.ndarray:
        from pvi_pipeline.sim.env import HOME_ACTION

        target = HOME_ACTION + self._rng.normal(0.0, self.noise_rad, ACTION_DIM)
        target[[6, 13]] = self._rng.uniform(0.0, 1.0, 2)
        return target.astype(np.float32)


SANITY_POLICIES = {
    "expert": ExpertPolicy,
    "zero": ZeroPolicy,
    "random": RandomPolicy,
    "jitter": JitterPolicy,
}
