"""press_then_pick (memory task): press the spring-return button with the left arm, then pick up
and lift the red cube with the right arm.

The cap springs back, so no single frame shows the press; the task latches it internally. Success
= the left arm pressed the button before the cube left the table AND the cube ends lifted in the
right gripper. Lifting without pressing is a failure.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import add_box_body
from pvi_pipeline.sim.tasks import buttons
from pvi_pipeline.sim.tasks.base import CLOSED, OPEN, PICK_QUAT, TABLE_GEOM, Plan, Task, TaskSpec, fingers, wp
from pvi_pipeline.sim.tasks.buttons import PRESS_TCP_ABOVE_TOP

CUBE_HALF = 0.02
LIFT_Z = 0.10
PRESS_QUAT = PICK_QUAT["left"]
# 6 mm deeper than for a plain button: the spring resists and the press must reach 8 mm.
PRESS_TCP_Z = PRESS_TCP_ABOVE_TOP - 0.006


class PressThenPick(Task):
    spec = TaskSpec(
        name="press_then_pick",
        family="memory",
        instruction="press the green button with the left arm, then pick up the red cube with the right arm",
        max_steps=280,
    )

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        buttons.add_button(spec, "button", rgba=(0, 0.8, 0, 1), spring_return=True)
        add_box_body(spec, "box", (CUBE_HALF,) * 3, (1, 0, 0, 1), mass=0.05)

    def sample_init(self, rng):
        button = rng.uniform([-0.2, 0.42], [-0.1, 0.58])
        box = rng.uniform([0.05, 0.4], [0.2, 0.6])
        return {"button": button, "box": np.array([box[0], box[1], CUBE_HALF, 1, 0, 0, 0])}

    def apply_init(self, data, init) -> None:
        buttons.place_button(self.model, "button", init["button"])
        data.joint("box_joint").qpos[:] = init["box"]

    def bind(self, model) -> None:
        super().bind(model)
        self._left_arm = [n for n in self.robot_geoms() if n.startswith("vx300s_left/")]

    def reset_episode(self) -> None:
        self.pressed_at: int | None = None  # control step of the first valid press
        self._t = 0

    def after_step(self, data) -> None:
        self._t += 1
        if self.pressed_at is None and buttons.depth(data, "button") >= buttons.PRESSED_DEPTH:
            cube_on_table = data.body("box").xpos[2] < CUBE_HALF + 0.01
            if cube_on_table and self.touching(data, self._left_arm, ["button_cap"]):
                self.pressed_at = self._t

    def cube_lifted(self, data) -> bool:
        pairs = self.contacts(data)
        return (
            data.body("box").xpos[2] > LIFT_Z
            and self.touching(data, ["box"], fingers("right"), pairs)
            and not self.touching(data, ["box"], [TABLE_GEOM], pairs)
        )

    def success(self, data) -> bool:
        return self.pressed_at is not None and self.cube_lifted(data)

    def plan(self, data) -> Plan:
        cap = data.body("button_cap").xpos.copy()
        box = data.body("box").xpos.copy()
        top = np.array([cap[0], cap[1], buttons.cap_top_z()])
        qr = PICK_QUAT["right"]
        return Plan(
            left=[
                wp(50, top + [0, 0, 0.08], PRESS_QUAT, CLOSED),
                wp(75, top + [0, 0, PRESS_TCP_Z], PRESS_QUAT, CLOSED),
                wp(90, top + [0, 0, PRESS_TCP_Z], PRESS_QUAT, CLOSED),
                wp(115, top + [0, 0, 0.10], PRESS_QUAT, CLOSED),
            ],
            right=[
                wp(90, box + [0, 0, 0.10], qr, CLOSED),
                wp(130, box + [0, 0, 0.08], qr, OPEN),
                wp(160, box + [0, 0, 0.015], qr, OPEN),
                wp(185, box + [0, 0, 0.015], qr, CLOSED),
                wp(230, box + [0, 0, 0.20], qr, CLOSED),
            ],
        )


TASK = PressThenPick
