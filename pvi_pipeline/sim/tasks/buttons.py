"""A push button built from primitives: a fixed housing and a cap on a vertical slide joint.

spring_return=True: a 300 N/m spring pushes the cap back up (nothing in a later frame shows it was
pressed). False: no spring and joint friction hold the cap where it was pushed (it stays down).
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import finger_geoms
from pvi_pipeline.sim.tasks.base import ON_GEOM

HOUSING_HALF = (0.035, 0.035, 0.01)
CAP_RADIUS, CAP_HALF_HEIGHT = 0.025, 0.012
TRAVEL = 0.012  # m of cap travel
PRESSED_DEPTH = 0.008  # m of travel that counts as pressed
CAP_MASS = 0.02
# The tilted, closed fingertips reach ~2.5 cm below the TCP: this TCP height pushes the cap ~1 cm.
PRESS_TCP_ABOVE_TOP = 0.012


def add_button(spec: mujoco.MjSpec, name: str, rgba, spring_return: bool) -> None:
    """Body `<name>` (housing, geom `<name>_housing`) with child `<name>_cap` on slide joint `<name>_press`."""
    housing = spec.worldbody.add_body(name=name, pos=(0, 0.5, HOUSING_HALF[2]))
    housing.add_geom(
        name=f"{name}_housing", type=mujoco.mjtGeom.mjGEOM_BOX, size=HOUSING_HALF, rgba=(0.75, 0.75, 0.75, 1)
    )
    inertia = CAP_MASS * np.array(
        [(3 * CAP_RADIUS**2 + (2 * CAP_HALF_HEIGHT) ** 2) / 12] * 2 + [CAP_RADIUS**2 / 2]
    )
    cap = housing.add_body(
        name=f"{name}_cap", pos=(0, 0, HOUSING_HALF[2] + CAP_HALF_HEIGHT), explicitinertial=True,
        mass=CAP_MASS, ipos=(0, 0, 0), inertia=inertia,
        gravcomp=1.0,  # soft joint friction alone lets a weighted cap creep down over seconds
    )  # fmt: skip
    cap.add_joint(
        name=f"{name}_press", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=(0, 0, 1), range=(-TRAVEL, 0.0),
        limited=mujoco.mjtLimited.mjLIMITED_TRUE, solref_limit=(0.004, 1.0),
        stiffness=300.0 if spring_return else 0.0, damping=2.0 if spring_return else 5.0,
        frictionloss=0.0 if spring_return else 1.0,
    )  # fmt: skip
    cap.add_geom(
        name=f"{name}_cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=(CAP_RADIUS, CAP_HALF_HEIGHT, 0), rgba=rgba,
        condim=3, friction=(1, 0.005, 0.0001),
    )  # fmt: skip
    # The housing is welded to the world, so MuJoCo's parent-child filter does not apply: without
    # this the cap collides with its own housing and pops back out.
    spec.add_exclude(bodyname1=name, bodyname2=f"{name}_cap")


def place_button(model: mujoco.MjModel, name: str, xy) -> None:
    """Move the (fixed) button housing; a model edit, so call it at every reset."""
    model.body(name).pos[:2] = xy


def depth(data: mujoco.MjData, name: str) -> float:
    """How far the cap is pushed in (m, >= 0)."""
    return float(-data.joint(f"{name}_press").qpos[0])


def cap_top_z() -> float:
    return 2 * HOUSING_HALF[2] + 2 * CAP_HALF_HEIGHT


# Control steps the fingers must stay on the cap while pushing it in; a slap is over sooner.
PRESS_STEPS = 5


class PressLatch:
    """Remembers a deliberate press of button `name` by one arm's fingers.

    It latches once that arm's fingers (and no other robot geom) have stayed on the cap for
    PRESS_STEPS steps or more, starting above PRESSED_DEPTH and ending at or past it. A cap dipped
    by a slap, pushed in by a wrist or by the other arm, or already down when the fingers arrived,
    never counts.
    """

    def __init__(self, task, name: str):
        """`task`: the bound Task (for its geom lookups); build the latch in `Task.bind`."""
        self.task, self.name, self.cap = task, name, [f"{name}_cap"]
        self.robot = task.robot_geoms()
        self.reset(arm=None)

    def reset(self, arm: str | None) -> None:
        self.arm = arm
        self.pressed_at: int | None = None  # control step of the press
        self._t = 0
        self._contact_steps = 0  # steps of the current finger contact
        self._depth_before_contact = 0.0
        self._last_depth = 0.0

    def update(self, data: mujoco.MjData, may_latch: bool = True) -> None:
        """Call after every control step; `may_latch=False` for steps where a press must not count."""
        self._t += 1
        now = depth(data, self.name)
        if self.pressed_at is None:
            if may_latch and self.arm is not None and self._only_fingers_on_cap(data):
                if self._contact_steps == 0:
                    self._depth_before_contact = self._last_depth
                self._contact_steps += 1
                pushed_through = self._depth_before_contact < PRESSED_DEPTH <= now
                if self._contact_steps >= PRESS_STEPS and pushed_through:
                    self.pressed_at = self._t
            else:
                self._contact_steps = 0
        self._last_depth = now

    def _only_fingers_on_cap(self, data) -> bool:
        own = finger_geoms(self.arm)
        if not self.task.near(data, own, self.cap, ON_GEOM):
            return False
        return not self.task.near(data, [g for g in self.robot if g not in own], self.cap, ON_GEOM)

    def released(self, data) -> bool:
        """No robot geom is on the cap any more."""
        return not self.task.near(data, self.robot, self.cap, ON_GEOM)
