"""Closed-loop env for one task: gym-aloha conventions (50 Hz, 14-d absolute joint actions,
normalized grippers) on our own MjSpec-built scene, with no process-wide state.

    env = make_env("transfer_cube", image_size=(240, 320), render=True)
    obs = env.reset(seed=0)     # {"images": {view: uint8[H, W, 3]}, "state": float32[14],
                                #  "environment_state": float32[E] (object poses), "instruction": str}
    obs = env.step(action)      # action float32[14]
    env.success()
"""

from __future__ import annotations

import mujoco
import numpy as np
from gym_aloha.constants import (
    normalize_puppet_gripper_position,
    unnormalize_puppet_gripper_position,
)

from pvi_pipeline.schemas.keys import ACTION_DIM, VIEWS
from pvi_pipeline.sim.scene import HOME_QPOS, NUM_ARM_QPOS, SceneRenderer, build_model
from pvi_pipeline.sim.tasks import make_task
from pvi_pipeline.sim.tasks.base import diverged

FPS = 50
PHYSICS_DT = 0.002
SUBSTEPS = 10  # 10 x 2 ms = 20 ms per control step


def action_to_ctrl(action: np.ndarray) -> np.ndarray:
    """14-d action -> 16 actuator targets (each gripper drives two mirrored finger slides)."""
    left_grip = unnormalize_puppet_gripper_position(action[6])
    right_grip = unnormalize_puppet_gripper_position(action[13])
    return np.concatenate([action[0:6], [left_grip, -left_grip], action[7:13], [right_grip, -right_grip]])


def qpos_to_state(qpos: np.ndarray) -> np.ndarray:
    """16 arm qpos -> float32[14]: 6 joints + normalized left-finger position per arm (gym-aloha agent_pos)."""
    return np.concatenate(
        [
            qpos[0:6],
            [normalize_puppet_gripper_position(qpos[6])],
            qpos[8:14],
            [normalize_puppet_gripper_position(qpos[14])],
        ]
    ).astype(np.float32)


# The action that holds the start pose: arm joints at home, grippers at their home finger position.
HOME_ACTION = qpos_to_state(HOME_QPOS)


class SimEnv:
    """One task's scene, data and renderer. Deterministic: reset(seed) fixes the whole episode."""

    fps = FPS

    def __init__(self, task: str, image_size=(240, 320), render: bool = True):
        self.task = make_task(task)
        self.spec = self.task.spec
        self.instruction = self.spec.instruction
        self.max_steps = self.spec.max_steps
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.model = build_model(self.task.edit_scene, self.image_size)
        if abs(self.model.opt.timestep - PHYSICS_DT) > 1e-12:
            raise RuntimeError(f"scene timestep {self.model.opt.timestep} != {PHYSICS_DT}")
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self.renderer = SceneRenderer(self.model, self.image_size, VIEWS) if render else None
        self.t = 0
        self.episode = -1  # bumped by reset; experts use it to notice a new episode
        self.seed: int | None = None

    @property
    def views(self) -> tuple[str, ...]:
        return VIEWS if self.renderer is not None else ()

    def reset(self, seed: int) -> dict:
        """Start pose + seeded task layout (the task's init_for_seed: its own RandomState, no globals)."""
        if seed is None:
            raise ValueError("SimEnv.reset needs an integer seed (episodes must be reproducible)")
        self.seed = int(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:NUM_ARM_QPOS] = HOME_QPOS
        self.data.ctrl[:] = HOME_QPOS
        self.task.apply_init(self.data, self.task.init_for_seed(self.seed))
        self.task.reset_episode()
        mujoco.mj_forward(self.model, self.data)
        self.t = 0
        self.episode += 1
        return self.observation()

    def step(self, action, render: bool = True) -> dict:
        """Apply absolute joint targets (gym-aloha convention) for one 20 ms control step.

        render=False leaves the observation's images empty (a policy that will never look at
        this step's frame; rendering is most of a rollout's time)."""
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(
                f"action must be {ACTION_DIM} finite numbers, got shape {action.shape}: {action}"
            )
        if self.t == 0 and self.seed is None:
            raise RuntimeError("call reset(seed) before step()")
        self.data.ctrl[:] = action_to_ctrl(action)
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.task.after_step(self.data)
        self.t += 1
        return self.observation(render)

    def observation(self, render: bool = True) -> dict:
        images = self.renderer.render(self.data) if self.renderer is not None and render else {}
        return {
            "images": images,
            "state": self.state(),
            "environment_state": self.task.environment_state(self.data),
            "instruction": self.instruction,
        }

    def state(self) -> np.ndarray:
        return qpos_to_state(self.data.qpos)

    def success(self) -> bool:
        # Once MuJoCo has reset diverged physics mid-episode, nothing after it is an achievement.
        return not diverged(self.data) and bool(self.task.success(self.data))

    @property
    def done(self) -> bool:
        return self.t >= self.max_steps

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


def make_env(task: str, image_size=(240, 320), render: bool = True) -> SimEnv:
    """A closed-loop env for a registered task; image_size is (H, W)."""
    return SimEnv(task, image_size=image_size, render=render)
