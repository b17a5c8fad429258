"""press_then_pick (memory task): press the spring-return button with the left arm, then pick up
and lift the red cube with the right arm.

The cap springs back, so no single frame shows the press; the task latches it internally. Success
= the left arm's fingers pressed the button (`buttons.PressLatch`: not a slap, a wrist or the right
arm) before the cube left the table AND the right gripper alone holds the cube lifted (both
fingers, no left-arm geom on it) for HOLD_STEPS steps in a row. Lifting without pressing fails.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import add_box_body
from pvi_pipeline.sim.tasks import buttons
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
    env_bodies = ("box",)
    env_buttons = ("button",)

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
        self._left_arm = self.arm_geoms("left")
        self.press = buttons.PressLatch(self, "button")

    def reset_episode(self) -> None:
        self.press.reset(arm="left")
        self.lifted_steps = Streak()

    @property
    def pressed_at(self) -> int | None:
        """Control step of the first valid press, None if none yet."""
        return self.press.pressed_at

    def after_step(self, data) -> None:
        # A press counts only while the cube is still on the table (press, then pick).
        self.press.update(data, may_latch=data.body("box").xpos[2] < CUBE_HALF + 0.01)
        self.lifted_steps.update(self.cube_lifted(data))

    def cube_lifted(self, data) -> bool:
        """The right gripper alone holds the cube in the air."""
        return (
            data.body("box").xpos[2] > LIFT_Z
            and self.grasped(data, ["box"], "right")
            and not self.touching(data, ["box"], [TABLE_GEOM])
            and not self.near(data, ["box"], self._left_arm, ON_GEOM)
        )

    def success(self, data) -> bool:
        return self.pressed_at is not None and self.lifted_steps.held and self.cube_lifted(data)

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
