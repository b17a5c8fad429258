"""transfer_cube: the right arm picks the red cube and hands it to the left arm (gym-aloha's task,
with ACT's waypoints compressed from 400 to 300 steps).

Success: the right gripper once held the cube in the air (latched), and now the left gripper
pinches it (both fingers) above 10 cm, away from the table and the right fingers, for HOLD_STEPS
steps in a row. A cube flung up that brushes a left finger is not a handover.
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
    fingers,
    wp,
)

CUBE_HALF = 0.02
LIFT_Z = 0.10  # cube centre height that counts as "in the air"
MEET = np.array([0.0, 0.5, 0.25])  # handover point
MEET_LEFT_QUAT = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # left TCP rolled 90 deg


class TransferCube(Task):
    spec = TaskSpec(
        name="transfer_cube",
        family="coordination",
        instruction="pick up the red cube with the right arm and hand it over to the left arm",
        max_steps=300,
    )
    env_bodies = ("box",)

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        add_box_body(spec, "box", (CUBE_HALF,) * 3, (1, 0, 0, 1), mass=0.05)

    def sample_init(self, rng):
        # gym-aloha's sample_box_pose ranges, resting on the table instead of dropped from 5 cm.
        xy = rng.uniform([0.0, 0.4], [0.2, 0.6])
        return {"box": np.array([xy[0], xy[1], CUBE_HALF, 1, 0, 0, 0])}

    def reset_episode(self) -> None:
        self.right_touched = False  # a right finger reached the cube at some step
        self.right_carried = False  # the right gripper held the cube in the air at some step
        self.left_hold = Streak()

    def after_step(self, data) -> None:
        pairs = self.contacts(data)
        self.right_touched |= self.near(data, ["box"], fingers("right"), ON_GEOM)
        self.right_carried |= self.in_air(data, pairs) and self.grasped(data, ["box"], "right")
        self.left_hold.update(self.handed_over(data, pairs))

    def outcome(self) -> dict:
        """How far a failure got: the right hand reached the cube, then lifted it (the handover
        is the rest of success)."""
        return {"reached_cube": self.right_touched, "lifted_cube": self.right_carried}

    def in_air(self, data, pairs) -> bool:
        # bool(): a numpy comparison would make the lifted latch a numpy bool, which eval's JSON
        # outcome cannot hold
        high = bool(data.body("box").xpos[2] > LIFT_Z)
        return high and not self.touching(data, ["box"], [TABLE_GEOM], pairs)

    def handed_over(self, data, pairs) -> bool:
        """The end state: the left gripper alone holds the cube in the air."""
        return (
            self.in_air(data, pairs)
            and self.grasped(data, ["box"], "left")
            and not self.near(data, ["box"], fingers("right"), ON_GEOM)
        )

    def success(self, data) -> bool:
        return self.right_carried and self.left_hold.held and self.handed_over(data, self.contacts(data))

    def plan(self, data) -> Plan:
        box = data.body("box").xpos.copy()
        pick = PICK_QUAT["right"]
        return Plan(
            left=[
                wp(75, MEET + [-0.1, 0, -0.02], MEET_LEFT_QUAT, OPEN),
                wp(195, MEET + [0.02, 0, -0.02], MEET_LEFT_QUAT, OPEN),
                wp(232, MEET + [0.02, 0, -0.02], MEET_LEFT_QUAT, CLOSED),
                wp(270, MEET + [-0.1, 0, -0.02], MEET_LEFT_QUAT, CLOSED),
            ],
            right=[
                wp(67, box + [0, 0, 0.08], pick, OPEN),
                wp(97, box + [0, 0, 0.015], pick, OPEN),
                wp(127, box + [0, 0, 0.015], pick, CLOSED),
                wp(157, MEET + [0.05, 0, 0], pick, CLOSED),  # 30 steps: the wrist unrolls from corner grasps
                wp(165, MEET, pick, CLOSED),
                wp(232, MEET, pick, OPEN),
                wp(270, MEET + [0.1, 0, 0], pick, OPEN),
            ],
        )


TASK = TransferCube
