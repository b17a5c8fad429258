"""insertion: the left arm picks the blue socket, the right arm picks the red peg, and they meet in
the air so the peg goes into the socket and touches the pin (gym-aloha's task; ACT's waypoints
compressed to 300 steps, final offset +-0.04 instead of +-0.05 so the peg reaches the pin; a peg grasped off-centre is pushed further in).

Success: the peg touches the pin while the left gripper pinches the socket and the right one the
peg, neither object touching the table, for HOLD_STEPS steps in a row.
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

PEG_HALF = (0.06, 0.01, 0.01)
SOCKET_WALLS = {  # name: (pos, half size), as in gym-aloha's bimanual_viperx_insertion.xml
    "socket-1": ((0, 0, -0.02), (0.06, 0.018, 0.002)),
    "socket-2": ((0, 0, 0.02), (0.06, 0.018, 0.002)),
    "socket-3": ((0, 0.02, 0), (0.06, 0.002, 0.018)),
    "socket-4": ((0, -0.02, 0), (0.06, 0.002, 0.018)),
}
PIN = ((0, 0, 0), (0.04, 0.01, 0.01))
SOCKET_REST_Z = 0.022  # bottom wall resting on the table
MEET = np.array([0.0, 0.5, 0.15])
INSERT_OFFSET = 0.04
LIFT_RIGHT = 0.00715  # ACT's height correction of the peg relative to the socket
ALIGN_STEP = 214  # both objects lifted and held apart: measure the misalignment here


class Insertion(Task):
    spec = TaskSpec(
        name="insertion",
        family="alignment",
        instruction="pick up the red peg and the blue socket and insert the peg into the socket",
        max_steps=300,
    )
    env_bodies = ("peg", "socket")

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        add_box_body(spec, "peg", PEG_HALF, (1, 0, 0, 1), mass=0.05)
        mass = 0.05
        socket = spec.worldbody.add_body(
            name="socket", pos=(-0.2, 0.5, SOCKET_REST_Z), explicitinertial=True, mass=mass,
            ipos=(0, 0, 0), inertia=mass / 3.0 * np.array([0.02**2 * 2, 0.06**2 + 0.02**2, 0.06**2 + 0.02**2]),
        )  # fmt: skip
        socket.add_freejoint(name="socket_joint")
        for name, (pos, half) in SOCKET_WALLS.items():
            socket.add_geom(
                name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos, size=half, rgba=(0, 0, 1, 1), condim=4,
                solimp=(2, 1, 0.01, 0.5, 2), solref=(0.01, 1), friction=(1, 0.05, 0.001),
            )  # fmt: skip
        socket.add_geom(
            name="pin", type=mujoco.mjtGeom.mjGEOM_BOX, pos=PIN[0], size=PIN[1], rgba=(1, 0, 0, 1), condim=4,
            solimp=(2, 1, 0.01, 0.5, 2), solref=(0.01, 1), friction=(1, 0.005, 0.0001),
        )  # fmt: skip

    def sample_init(self, rng):
        # gym-aloha's sample_insertion_pose ranges, resting on the table.
        peg = rng.uniform([0.1, 0.4], [0.2, 0.6])
        socket = rng.uniform([-0.2, 0.4], [-0.1, 0.6])
        return {
            "peg": np.array([peg[0], peg[1], PEG_HALF[2], 1, 0, 0, 0]),
            "socket": np.array([socket[0], socket[1], SOCKET_REST_Z, 1, 0, 0, 0]),
        }

    def reset_episode(self) -> None:
        self.inserted = Streak()

    def after_step(self, data) -> None:
        self.inserted.update(self.peg_in_socket(data, self.contacts(data)))

    def peg_in_socket(self, data, pairs) -> bool:
        """The end state: both held in the air by their own grippers, the peg on the pin."""
        socket = [*SOCKET_WALLS, "pin"]
        return (
            self.near(data, ["peg"], ["pin"], ON_GEOM)
            and self.grasped(data, socket, "left")
            and self.grasped(data, ["peg"], "right")
            and not self.touching(data, ["peg"], [TABLE_GEOM], pairs)
            and not self.touching(data, socket, [TABLE_GEOM], pairs)
        )

    def success(self, data) -> bool:
        return self.inserted.held and self.peg_in_socket(data, self.contacts(data))

    def refine_plan(self, data, plan: Plan, t: int) -> None:
        # Both objects are held apart in the air by now. A grasp that lands off-centre along the
        # peg leaves it short of the pin: push the peg's last approach further by that amount.
        if t != ALIGN_STEP:
            return
        gap = data.body("peg").xpos[0] - data.body("socket").xpos[0]
        expected_final = gap - 2 * (0.1 - INSERT_OFFSET)  # the TCPs close in by this much
        push = float(np.clip(2 * INSERT_OFFSET - expected_final, -0.02, 0.0))
        for waypoint in plan.right:
            if waypoint.t > ALIGN_STEP:
                waypoint.xyz = waypoint.xyz + [push, 0.0, 0.0]

    def plan(self, data) -> Plan:
        peg = data.body("peg").xpos.copy()
        socket = data.body("socket").xpos.copy()
        ql, qr = PICK_QUAT["left"], PICK_QUAT["right"]
        socket_grasp = socket + [0, 0, -0.002]
        peg_grasp = peg + [0, 0, 0.01]
        return Plan(
            left=[
                wp(90, socket + [0, 0, 0.08], ql, OPEN),
                wp(128, socket_grasp, ql, OPEN),
                wp(165, socket_grasp, ql, CLOSED),
                wp(214, MEET + [-0.1, 0, 0], ql, CLOSED),
                wp(255, MEET + [-INSERT_OFFSET, 0, 0], ql, CLOSED),
            ],
            right=[
                wp(90, peg + [0, 0, 0.08], qr, OPEN),
                wp(128, peg_grasp, qr, OPEN),
                wp(165, peg_grasp, qr, CLOSED),
                wp(214, MEET + [0.1, 0, LIFT_RIGHT], qr, CLOSED),
                wp(255, MEET + [INSERT_OFFSET, 0, LIFT_RIGHT], qr, CLOSED),
            ],
        )


TASK = Insertion
