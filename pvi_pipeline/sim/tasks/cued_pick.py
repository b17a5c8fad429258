"""cued_pick (memory task): two identical blue cubes, one on each side of the table; a lamp on the
far edge lights on one side for the first second (CUE_STEPS), then goes dark. Pick up and lift the
cube on the side that was lit, with the arm on that side.

Why the current frame is not enough: the lamps are visual only (no collision) and the expert keeps
both arms at home until DECIDE_STEP (2 s), so from CUE_STEPS to DECIDE_STEP every rendered frame,
the robot state and the environment state (the two cube poses) are identical for the two cue
sides, given the same cube positions (tests/test_sim_cued_pick.py checks it bit for bit at
CUE_STEPS and DECIDE_STEP). At the decision step a policy that sees only the current frame can at
best guess the side: its current-frame ceiling is 50 %. The expert's first move after it opens the
cued arm's gripper fully within OPEN_STEPS, so the choice is a large action at once (with a reach
that starts by turning the wrist, left and right chunks at the decision step differ little, and
the memory earns the loss almost nothing: measured on revision 1). An 8-frame window at 4 fps (1.75 s) still
holds the lit lamp at DECIDE_STEP (it reaches back to step 12.5). A memoryless policy could beat
the ceiling only by writing the cue into the robot's own pose while the lamp is lit, which the
demonstrations never do.

The cue side is a hidden latch: it stays out of `environment_state` (the two cube poses only), so
the low-dim mode sees the current state only, too. Seeds come in counterbalanced pairs (2k, 2k+1:
one layout, both cues; `init_for_seed`), so the layout carries no information about the side either.

Success: the cued cube is pinched by a gripper (both fingers of one arm), above 10 cm and off the
table, for HOLD_STEPS steps in a row, and no robot geom ever touched the other cube, nor was it
ever lifted (latched: touching the wrong cube fails the episode for good).
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import ARMS, add_box_body, tcp_site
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
CUBE_RGBA = (0.1, 0.35, 0.9, 1)
LIFT_Z = 0.10  # cube centre height that counts as lifted
# Wrong cube centre above this = lifted (or knocked onto something): the episode has failed.
WRONG_LIFT_Z = CUBE_HALF + 0.01
# Control steps (50 Hz) the cued lamp is lit from reset: frames 0..CUE_STEPS-1 show it.
CUE_STEPS = 50
# The expert holds both arms at home until this step, then reaches for the cued cube.
DECIDE_STEP = 100
# Steps in which the cued arm's gripper opens after DECIDE_STEP, before the arm moves.
OPEN_STEPS = 6
# One lamp per side on the table's far edge: a flat dome, no collision, only its colour changes.
LAMP_XY = {"left": (-0.13, 0.76), "right": (0.13, 0.76)}
LAMP_RADIUS = 0.025
# A finger this close to a cube: the policy went for that cube (`outcome`).
REACH_M = 0.02
LAMP_DARK = (0.45, 0.42, 0.38, 1.0)
LAMP_LIT = (1.0, 0.85, 0.1, 1.0)


def cube(side: str) -> str:
    return f"cube_{side}"


def lamp(side: str) -> str:
    return f"lamp_{side}"


class CuedPick(Task):
    spec = TaskSpec(
        name="cued_pick",
        family="memory",
        # The same words for both sides, and only words the tiny VLM's vocabulary has.
        instruction="pick up the target cube with the arm on its side",
        max_steps=280,
        current_frame_ceiling=0.5,  # a guess of the side (module docstring)
        revision=2,  # 1: counterbalanced seed pairs (init_for_seed); 2: the gripper opens first
    )
    env_bodies = (cube("left"), cube("right"))

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        for side in ARMS:
            add_box_body(spec, cube(side), (CUBE_HALF,) * 3, CUBE_RGBA, mass=0.05)
            spec.worldbody.add_geom(
                name=lamp(side),
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=(LAMP_RADIUS, 0, 0),
                pos=(*LAMP_XY[side], 0.004),
                rgba=LAMP_DARK,
                contype=0,
                conaffinity=0,
            )

    def bind(self, model) -> None:
        super().bind(model)
        self._robot_ids = {self.geom_id(n) for n in self.robot_geoms()}
        self._all_fingers = [*fingers("left"), *fingers("right")]
        self.cue = "left"

    def sample_init(self, rng):
        left = rng.uniform([-0.2, 0.42], [-0.06, 0.58])
        right = rng.uniform([0.06, 0.42], [0.2, 0.58])
        pose = lambda xy: np.array([xy[0], xy[1], CUBE_HALF, 1, 0, 0, 0])  # noqa: E731
        return {cube("left"): pose(left), cube("right"): pose(right), "cue": np.array([rng.randint(2)])}

    def init_for_seed(self, seed: int):
        """Counterbalanced: seeds 2k and 2k+1 share one cube layout (drawn from seed k) with
        opposite cues (even seed: left). Over paired seeds the layout says nothing about the side,
        so a policy cannot learn the side from where the cubes are. With a random cue per layout,
        60 demos let a low-dim policy memorize each layout's side from the cube poses, the one
        shortcut that makes the cue unnecessary in training and useless on new seeds."""
        init = self.sample_init(np.random.RandomState(seed // 2))
        return {**init, "cue": np.array([seed % 2])}

    def apply_init(self, data, init) -> None:
        for side in ARMS:
            data.joint(f"{cube(side)}_joint").qpos[:] = init[cube(side)]
        self.cue = ARMS[int(init["cue"][0])]

    @property
    def other(self) -> str:
        """The side of the wrong cube."""
        return "right" if self.cue == "left" else "left"

    def reset_episode(self) -> None:
        self.steps = 0
        self.wrong_touched = False  # a robot geom touched the wrong cube, or it left the table
        self.lifted_steps = Streak()
        self.went_for: str | None = None  # the first cube a finger came within REACH_M of
        self._light_lamps()

    def _light_lamps(self) -> None:
        """The cued lamp lit while steps < CUE_STEPS, both dark after. A model edit (rendering
        only), made from the step count alone, so a replay renders the same frames."""
        for side in ARMS:
            lit = side == self.cue and self.steps < CUE_STEPS
            self.model.geom_rgba[self.geom_id(lamp(side))] = LAMP_LIT if lit else LAMP_DARK

    def after_step(self, data) -> None:
        self.steps += 1
        self._light_lamps()
        self.wrong_touched |= self.touches_wrong_cube(data)
        self.lifted_steps.update(self.cued_lifted(data))
        if self.went_for is None:
            self.went_for = next(
                (s for s in ARMS if self.near(data, self._all_fingers, [cube(s)], REACH_M)), None
            )

    def outcome(self) -> dict:
        """Memory apart from grasping: did the policy go for the cued cube (a policy without the
        cue is at the 50 % ceiling here, however well it grasps)."""
        return {"cue": self.cue, "went_for": self.went_for, "chose_cued_side": self.went_for == self.cue}

    def touches_wrong_cube(self, data) -> bool:
        """A robot geom touches (or a finger is on) the other cube, or it has left the table."""
        wrong = cube(self.other)
        wrong_id = self.geom_id(wrong)
        for i in range(data.ncon):
            g1, g2 = int(data.contact[i].geom1), int(data.contact[i].geom2)
            if (g1 == wrong_id and g2 in self._robot_ids) or (g2 == wrong_id and g1 in self._robot_ids):
                return True
        return data.body(wrong).xpos[2] > WRONG_LIFT_Z or self.near(data, self._all_fingers, [wrong], ON_GEOM)

    def cued_lifted(self, data) -> bool:
        """The end state: a gripper pinches the cued cube in the air."""
        name = cube(self.cue)
        return (
            data.body(name).xpos[2] > LIFT_Z
            and any(self.grasped(data, [name], arm) for arm in ARMS)
            and not self.touching(data, [name], [TABLE_GEOM])
        )

    def success(self, data) -> bool:
        return not self.wrong_touched and self.lifted_steps.held and self.cued_lifted(data)

    def plan(self, data) -> Plan:
        return self.pick_plan(data, self.cue)

    def pick_plan(self, data, side: str) -> Plan:
        """Both arms still at home until DECIDE_STEP, then `side`'s arm picks and lifts `side`'s
        cube (tests pick the wrong side with it)."""
        site = data.site(tcp_site(side))
        home_xyz, home_quat = site.xpos.copy(), np.zeros(4)
        mujoco.mju_mat2Quat(home_quat, site.xmat)
        box = data.body(cube(side)).xpos.copy()
        q = PICK_QUAT[side]
        plan = Plan()
        plan.arm(side).extend(
            [
                wp(DECIDE_STEP, home_xyz, home_quat, CLOSED),  # hold: no turn-in-place before it
                # The choice shows at once: the cued arm's gripper opens fully in OPEN_STEPS (a
                # full-range action, where the first steps of a reach differ little by side).
                wp(DECIDE_STEP + OPEN_STEPS, home_xyz, home_quat, OPEN),
                wp(DECIDE_STEP + 28, home_xyz, q, OPEN),  # turn in place (60 deg in 22 steps)
                wp(DECIDE_STEP + 60, box + [0, 0, 0.08], q, OPEN),
                wp(DECIDE_STEP + 90, box + [0, 0, 0.015], q, OPEN),
                wp(DECIDE_STEP + 115, box + [0, 0, 0.015], q, CLOSED),
                wp(DECIDE_STEP + 150, box + [0, 0, 0.20], q, CLOSED),
            ]
        )
        return plan


TASK = CuedPick
