"""A push button built from primitives: a fixed housing and a cap on a vertical slide joint.

spring_return=True: a 300 N/m spring pushes the cap back up (nothing in a later frame shows it was
pressed). False: no spring and joint friction hold the cap where it was pushed (it stays down).
"""

from __future__ import annotations

import mujoco
import numpy as np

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
