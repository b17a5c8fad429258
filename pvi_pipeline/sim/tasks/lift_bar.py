"""lift_bar: both arms grasp a long bar near its ends and lift it, keeping it level.

Success: the bar's centre is above 12 cm, its long axis within 5 deg of horizontal, both grippers
pinch it (both fingers each) and it does not touch the table, for HOLD_STEPS steps in a row.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import add_box_body
from pvi_pipeline.sim.tasks.base import (
    CLOSED,
    OPEN,
    PICK_QUAT,
    TABLE_GEOM,
    Plan,
    Streak,
    Task,
    TaskSpec,
    wp,
)

BAR_HALF = (0.15, 0.012, 0.012)
GRASP_OFFSET = 0.10  # m from the bar centre to each grasp point
LIFT_Z = 0.12
MAX_TILT_DEG = 5.0


class LiftBar(Task):
    spec = TaskSpec(
        name="lift_bar",
        family="two-arm lift",
        instruction="lift the long orange bar with both arms and keep it level",
        max_steps=250,
    )
    env_bodies = ("bar",)

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        add_box_body(spec, "bar", BAR_HALF, (1.0, 0.5, 0.0, 1), mass=0.12)

    def sample_init(self, rng):
        xy = rng.uniform([-0.03, 0.44], [0.03, 0.56])
        return {"bar": np.array([xy[0], xy[1], BAR_HALF[2], 1, 0, 0, 0])}

    def reset_episode(self) -> None:
        self.lifted_steps = Streak()

    def after_step(self, data) -> None:
        self.lifted_steps.update(self.lifted(data))

    def lifted(self, data) -> bool:
        """The end state: held level in the air by both grippers."""
        bar = data.body("bar")
        long_axis = bar.xmat.reshape(3, 3)[:, 0]
        tilt = np.degrees(np.arcsin(min(1.0, abs(long_axis[2]))))
        return (
            bar.xpos[2] > LIFT_Z
            and tilt < MAX_TILT_DEG
            and self.grasped(data, ["bar"], "left")
            and self.grasped(data, ["bar"], "right")
            and not self.touching(data, ["bar"], [TABLE_GEOM])
        )

    def success(self, data) -> bool:
        return self.lifted_steps.held and self.lifted(data)

    def plan(self, data) -> Plan:
        bar = data.body("bar").xpos.copy()
        plan = Plan()
        for arm, sign in (("left", -1.0), ("right", 1.0)):
            grasp = bar + [sign * GRASP_OFFSET, 0, 0.01]
            q = PICK_QUAT[arm]
            plan.arm(arm).extend(
                [
                    wp(80, grasp + [0, 0, 0.08], q, OPEN),
                    wp(115, grasp, q, OPEN),
                    wp(140, grasp, q, CLOSED),
                    wp(200, grasp + [0, 0, 0.18], q, CLOSED),
                ]
            )
        return plan


TASK = LiftBar
