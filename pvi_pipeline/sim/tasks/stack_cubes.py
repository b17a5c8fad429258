"""stack_cubes: the right arm picks the red cube and stacks it on the green cube.

Success: the right gripper carried the red cube (latched: pinched, above stacking height), and
now it rests on top of the green one (centred within 2 cm, one cube height above it), the green
cube is on the table and no robot part is on the red cube, for HOLD_STEPS steps in a row. A cube
knocked onto the other is not a stack.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import add_box_body
from pvi_pipeline.sim.tasks.base import (
    CLOSED,
    ON_GEOM,
    OPEN,
    PICK_QUAT,
    TABLE_GEOM,
    Plan,
    Streak,
    Task,
    TaskSpec,
    wp,
)

CUBE_HALF = 0.02
# Red cube centre height that counts as carried: above where it sits once stacked (6 cm).
CARRY_Z = 4 * CUBE_HALF


class StackCubes(Task):
    spec = TaskSpec(
        name="stack_cubes",
        family="stacking",
        instruction="stack the red cube on top of the green cube",
        max_steps=250,
    )
    env_bodies = ("red_cube", "green_cube")
    friction_compensation = True

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        add_box_body(spec, "red_cube", (CUBE_HALF,) * 3, (1, 0, 0, 1), mass=0.05)
        add_box_body(spec, "green_cube", (CUBE_HALF,) * 3, (0, 0.8, 0, 1), mass=0.05)

    def bind(self, model) -> None:
        super().bind(model)
        self._robot = self.robot_geoms()

    def sample_init(self, rng):
        # Green nearer the centre, red further out: the carry is mostly along x. Large sideways
        # (y) carries with the pitched grasp drive the IK into wrist flips at the joint limits.
        red = rng.uniform([0.12, 0.42], [0.2, 0.58])
        green = np.array([rng.uniform(0.0, 0.05), np.clip(red[1] + rng.uniform(-0.04, 0.04), 0.42, 0.58)])
        pose = lambda xy: np.array([xy[0], xy[1], CUBE_HALF, 1, 0, 0, 0])  # noqa: E731
        return {"red_cube": pose(red), "green_cube": pose(green)}

    def reset_episode(self) -> None:
        self.carried = False  # the right gripper held the red cube above stacking height
        self.stacked_steps = Streak()

    def after_step(self, data) -> None:
        self.carried |= data.body("red_cube").xpos[2] > CARRY_Z and self.grasped(data, ["red_cube"], "right")
        self.stacked_steps.update(self.stacked(data))

    def stacked(self, data) -> bool:
        """The end state: red resting on green, green on the table, the robot off the red cube."""
        red, green = data.body("red_cube").xpos, data.body("green_cube").xpos
        pairs = self.contacts(data)
        return (
            np.linalg.norm(red[:2] - green[:2]) < 0.02
            and abs(red[2] - green[2] - 2 * CUBE_HALF) < 0.008
            and self.touching(data, ["green_cube"], [TABLE_GEOM], pairs)
            and not self.touching(data, ["red_cube"], [TABLE_GEOM], pairs)
            and not self.near(data, ["red_cube"], self._robot, ON_GEOM)
        )

    def success(self, data) -> bool:
        return self.carried and self.stacked_steps.held and self.stacked(data)

    def plan(self, data) -> Plan:
        red = data.body("red_cube").xpos.copy()
        green = data.body("green_cube").xpos.copy()
        q = PICK_QUAT["right"]
        place = green + [0, 0, 2 * CUBE_HALF + 0.017]
        return Plan(
            right=[
                wp(60, red + [0, 0, 0.08], q, OPEN),
                wp(90, red + [0, 0, 0.015], q, OPEN),
                wp(110, red + [0, 0, 0.015], q, CLOSED),
                wp(145, green + [0, 0, 0.13], q, CLOSED),
                wp(180, place, q, CLOSED),
                wp(195, place, q, CLOSED),
                wp(210, place, q, OPEN),
                wp(240, place + [0, 0, 0.10], q, OPEN),
            ]
        )


TASK = StackCubes
