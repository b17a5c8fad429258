"""What a task is: a spec, scene edits, seeded initial conditions, a strict success check and a
scripted expert plan. One subclass per file in this folder, registered in `tasks/__init__.py`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import ARMS, TABLE_GEOM, finger_geoms

# Gripper action convention (gym-aloha): normalized finger position, 0 = closed, 1 = open.
OPEN, CLOSED = 1.0, 0.0
# A geom this close to another is on it: resting and gripping contacts flicker on and off between
# control steps at ~0 mm, the distance does not.
ON_GEOM = 0.001
# Control steps (50 Hz) an end state must hold before it counts as success.
HOLD_STEPS = 10
# World-frame TCP orientations (wxyz). Identity = the home orientation of both TCP sites.
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def rot_y(quat, degrees: float) -> np.ndarray:
    """quat * R_y(degrees): pitch the TCP about its own y axis (positive tips the left gripper down)."""
    axis_angle = np.zeros(4)
    mujoco.mju_axisAngle2Quat(axis_angle, np.array([0.0, 1.0, 0.0]), np.deg2rad(degrees))
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(quat, dtype=np.float64), axis_angle)
    return out


# ACT's pick orientations: each gripper pitched 60 deg down toward the table centre.
PICK_QUAT = {"left": rot_y(IDENTITY, 60.0), "right": rot_y(IDENTITY, -60.0)}


@dataclass(frozen=True)
class TaskSpec:
    """Registry entry. max_steps: episode length at 50 Hz. current_frame_ceiling: the best success
    rate a policy that sees only the current frame and state can reach, where the task makes the
    current frame insufficient (memory tasks); None where the current frame suffices. revision:
    bumped when a change alters the episodes a seed produces, so experiments record new demos
    instead of reusing a dataset of the old task."""

    name: str
    family: str
    instruction: str
    max_steps: int
    current_frame_ceiling: float | None = None
    revision: int = 0


@dataclass
class Waypoint:
    """A TCP target for one arm at control step t. xyz: world metres; quat: wxyz; gripper: 0..1."""

    t: int
    xyz: np.ndarray
    quat: np.ndarray
    gripper: float


@dataclass
class Plan:
    """Waypoints per arm. The first waypoint of each arm is the home pose at t=0 (added by the expert)."""

    left: list[Waypoint] = field(default_factory=list)
    right: list[Waypoint] = field(default_factory=list)

    def arm(self, arm: str) -> list[Waypoint]:
        return self.left if arm == "left" else self.right


def wp(t: int, xyz, quat, gripper: float) -> Waypoint:
    return Waypoint(
        int(t), np.asarray(xyz, dtype=np.float64), np.asarray(quat, dtype=np.float64), float(gripper)
    )


class Task:
    """Base class. Subclasses set `spec` and implement the hooks below.

    Per-episode state (latches) lives on the instance; `reset_episode` clears it. The env calls
    `after_step` after every control step so a task can remember events no frame shows.
    """

    spec: TaskSpec
    # Expert option: push the big joints' targets past their friction deadband (tasks whose
    # last moves are small, e.g. placing one cube on another).
    friction_compensation: bool = False
    # What `environment_state` reports (LeRobot's `observation.environment_state`): the pose
    # (xyz + wxyz) of each free body, and each button's housing xy and cap depth. Object poses
    # only: hidden latches ("was pressed") stay out, so the low-dim mode sees what a camera could.
    env_bodies: tuple[str, ...] = ()
    env_buttons: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if not isinstance(getattr(cls, "spec", None), TaskSpec):
            raise TypeError(f"task class {cls.__name__} must define `spec = TaskSpec(...)`")

    # --- scene -----------------------------------------------------------------------------
    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies (primitive geoms, explicit inertia) to the base scene."""
        raise NotImplementedError

    def bind(self, model: mujoco.MjModel) -> None:
        """Look up ids once after compiling."""
        self.model = model
        self._geom_ids: dict[str, int] = {}

    def geom_id(self, name: str) -> int:
        if name not in self._geom_ids:
            gid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
            if gid < 0:
                raise KeyError(f"task {self.spec.name}: no geom named {name!r} in the scene")
            self._geom_ids[name] = gid
        return self._geom_ids[name]

    # --- episode ---------------------------------------------------------------------------
    def sample_init(self, rng: np.random.RandomState) -> dict[str, np.ndarray]:
        """Seeded initial conditions, e.g. {"box": [x, y, z, qw, qx, qy, qz]} for free bodies."""
        raise NotImplementedError

    def init_for_seed(self, seed: int) -> dict[str, np.ndarray]:
        """The initial conditions of episode `seed` (default: sample_init from its own RandomState)."""
        return self.sample_init(np.random.RandomState(seed))

    def apply_init(self, data: mujoco.MjData, init: dict[str, np.ndarray]) -> None:
        """Write the initial conditions into data (default: free-joint poses named `<body>_joint`)."""
        for body, pose in init.items():
            data.joint(f"{body}_joint").qpos[:] = pose

    def reset_episode(self) -> None:
        """Clear per-episode latches."""

    def after_step(self, data: mujoco.MjData) -> None:
        """Called after every control step."""

    def success(self, data: mujoco.MjData) -> bool:
        raise NotImplementedError

    def outcome(self) -> dict:
        """Facts about how the episode went beside success, JSON-able (e.g. which object the
        policy went for); booleans are summarised as rates by the eval. Default: none."""
        return {}

    def environment_state_names(self) -> list[str]:
        """One name per `environment_state` dimension, e.g. `box.x`, `button.depth`."""
        names = [f"{b}.{c}" for b in self.env_bodies for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]
        return names + [f"{b}.{c}" for b in self.env_buttons for c in ("x", "y", "depth")]

    def environment_state(self, data: mujoco.MjData) -> np.ndarray:
        """float32 [E]: the objects' current poses, in `environment_state_names` order."""
        from pvi_pipeline.sim.tasks import buttons

        parts = [np.concatenate([data.body(b).xpos, data.body(b).xquat]) for b in self.env_bodies]
        parts += [np.array([*data.body(b).xpos[:2], buttons.depth(data, b)]) for b in self.env_buttons]
        return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)

    def plan(self, data: mujoco.MjData) -> Plan:
        """The scripted expert's waypoints, from the privileged state right after reset."""
        raise NotImplementedError

    def refine_plan(self, data: mujoco.MjData, plan: Plan, t: int) -> None:
        """Called by the expert before each step t: adjust later waypoints from the current state
        (closed-loop corrections, e.g. for how an object sits in the gripper). Default: none."""

    # --- helpers for success checks -------------------------------------------------------
    def contacts(self, data: mujoco.MjData) -> set[tuple[int, int]]:
        """Pairs of touching geom ids, both orders."""
        pairs = set()
        for i in range(data.ncon):
            g1, g2 = int(data.contact[i].geom1), int(data.contact[i].geom2)
            pairs.add((g1, g2))
            pairs.add((g2, g1))
        return pairs

    def touching(self, data, names_a, names_b, pairs=None) -> bool:
        """True if any geom in names_a touches any geom in names_b."""
        pairs = self.contacts(data) if pairs is None else pairs
        ids_a = [self.geom_id(n) for n in names_a]
        ids_b = [self.geom_id(n) for n in names_b]
        return any((a, b) in pairs for a in ids_a for b in ids_b)

    def robot_geoms(self) -> list[str]:
        """Every geom of both arms (for "released" checks)."""
        names = []
        for gid in range(self.model.ngeom):
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, gid) or ""
            if name.startswith("vx300s_"):
                names.append(name)
        return names

    def arm_geoms(self, arm: str) -> list[str]:
        """Every geom of one arm."""
        return [n for n in self.robot_geoms() if n.startswith(f"vx300s_{arm}/")]

    def grasped(self, data, names, arm: str) -> bool:
        """Both fingers of `arm` are on the object (within ON_GEOM): pinched, not merely brushed by
        one finger."""
        return all(self.near(data, [finger], names, ON_GEOM) for finger in fingers(arm))

    def near(self, data, names_a, names_b, within: float) -> bool:
        """True if any geom in names_a is within `within` m of any geom in names_b. Contacts
        flicker on and off while one geom rests on another; the distance does not."""
        return any(
            mujoco.mj_geomDistance(self.model, data, self.geom_id(a), self.geom_id(b), within, None) < within
            for a in names_a
            for b in names_b
        )


def diverged(data: mujoco.MjData) -> bool:
    """The physics blew up during this episode: MuJoCo reset the whole state mid-episode (objects
    jump back to their model poses), so nothing after it is an achievement."""
    return data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0


class Streak:
    """Consecutive control steps a condition has held. A flung object that brushes the fingers
    for a frame, or a slap that dips a button, holds for a step or two; a grasp or press lasts."""

    def __init__(self):
        self.steps = 0

    def update(self, holds: bool) -> None:
        self.steps = self.steps + 1 if holds else 0

    @property
    def held(self) -> bool:
        """The condition has held for HOLD_STEPS steps in a row."""
        return self.steps >= HOLD_STEPS


def fingers(arm: str) -> tuple[str, str]:
    return finger_geoms(arm)


__all__ = [
    "ARMS",
    "CLOSED",
    "HOLD_STEPS",
    "IDENTITY",
    "ON_GEOM",
    "OPEN",
    "PICK_QUAT",
    "Plan",
    "Streak",
    "TABLE_GEOM",
    "Task",
    "TaskSpec",
    "Waypoint",
    "diverged",
    "fingers",
    "rot_y",
    "wp",
]
