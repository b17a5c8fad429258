"""Scripted experts: task waypoints -> mink IK in the same joint-controlled sim -> 14-d joint actions.

Per control step the TCP targets are interpolated (linear position and gripper, slerp orientation),
a mink FrameTask per TCP site plus a light PostureTask is solved with daqp under joint limits, and
the action is [q_ik[0:6], g_L, q_ik[8:14], g_R] (docs/reference/aloha_scenes.md §4). Because the IK runs
in the sim that is replayed, replaying the recorded actions from the same reset is bit-exact.

Each arm first turns its TCP to the first waypoint's orientation in place, then moves. At home the
wrist is nearly straight (wrist_angle -0.3), so forearm_roll and wrist_rotate are almost collinear;
if the waist yaws while the wrist pitches through straight, the IK compensates the yaw by rolling
both joints ~pi in opposite directions, with a sign set by round-off (random per episode).

    actions, ok = rollout_expert("transfer_cube", seed=0)          # fast screening, no images
    ok = replay(make_env("transfer_cube", render=True), 0, actions) # same episode, rendered
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from pvi_pipeline.sim.env import SimEnv, make_env
from pvi_pipeline.sim.scene import ARMS, HOME_QPOS, NUM_ARM_QPOS, build_model, tcp_site
from pvi_pipeline.sim.tasks.base import Plan, Waypoint

IK_ITERATIONS = 10
IK_POSITION_TOL = 1e-4  # m: stop iterating early once both TCPs are this close
POSTURE_COST = 1e-3
# rad/step of TCP rotation while turning in place at the start: ~29 steps for the 60 deg pick pitch.
ORIENT_RATE = 0.04


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: float) -> np.ndarray:
    dot = float(np.dot(q0, q1))
    if dot < 0.0:  # take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + alpha * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)


def interpolate(waypoints: list[Waypoint], t: int) -> tuple[np.ndarray, np.ndarray, float]:
    """TCP target (xyz, wxyz, gripper) at step t; holds the last waypoint after the end."""
    if t >= waypoints[-1].t:
        last = waypoints[-1]
        return last.xyz, last.quat, last.gripper
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        if a.t <= t < b.t:
            alpha = (t - a.t) / (b.t - a.t)
            xyz = a.xyz + alpha * (b.xyz - a.xyz)
            return xyz, slerp(a.quat, b.quat, alpha), a.gripper + alpha * (b.gripper - a.gripper)
    raise ValueError(f"waypoints must start at t=0 and increase, got {[w.t for w in waypoints]}")


def rotation_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Angle (rad) of the rotation between two unit wxyz quaternions."""
    return 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q0, q1))))))


def turn_in_place(waypoints: list[Waypoint]) -> Waypoint | None:
    """A waypoint that holds the start position and gripper while the TCP turns to the first target
    orientation, at ORIENT_RATE and within the first 2/3 of the first segment. None: no turn needed."""
    if len(waypoints) < 2:
        return None
    start, first = waypoints[0], waypoints[1]
    steps = int(np.ceil(rotation_angle(start.quat, first.quat) / ORIENT_RATE))
    t = start.t + min(steps, (first.t - start.t) * 2 // 3)
    if steps == 0 or t <= start.t:
        return None
    return Waypoint(t, start.xyz.copy(), first.quat.copy(), start.gripper)


class IKSolver:
    """mink IK on a robot-only copy of the scene (same arm kinematics, no task objects)."""

    def __init__(self):
        self.model = build_model()
        self.configuration = mink.Configuration(self.model)
        self.frame_tasks = {
            arm: mink.FrameTask(
                tcp_site(arm), "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3
            )
            for arm in ARMS
        }
        self.posture = mink.PostureTask(self.model, cost=POSTURE_COST)
        self.limits = [mink.ConfigurationLimit(self.model)]
        self.reset()

    def reset(self) -> None:
        self.configuration.update(HOME_QPOS.copy())
        self.posture.set_target(HOME_QPOS.copy())

    def home_pose(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """TCP (xyz, wxyz) at the start pose."""
        data = mujoco.MjData(self.model)
        data.qpos[:] = HOME_QPOS
        mujoco.mj_forward(self.model, data)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.site(tcp_site(arm)).xmat)
        return data.site(tcp_site(arm)).xpos.copy(), quat

    def solve(self, targets: dict[str, tuple[np.ndarray, np.ndarray]], dt: float) -> np.ndarray:
        """Joint positions (16) reaching the TCP targets; warm-started from the previous solution."""
        for arm, (xyz, quat) in targets.items():
            self.frame_tasks[arm].set_target(mink.SE3.from_rotation_and_translation(mink.SO3(quat), xyz))
        tasks = [*self.frame_tasks.values(), self.posture]
        for _ in range(IK_ITERATIONS):
            velocity = mink.solve_ik(self.configuration, tasks, dt, solver="daqp", limits=self.limits)
            self.configuration.integrate_inplace(velocity, dt)
            errors = [np.linalg.norm(self.frame_tasks[a].compute_error(self.configuration)[:3]) for a in ARMS]
            if max(errors) < IK_POSITION_TOL:
                break
        return self.configuration.q.copy()


class ScriptedExpert:
    """expert.act(obs) -> float32[14]. Plans from the env's privileged state at each new episode."""

    def __init__(self, env: SimEnv, ik: IKSolver | None = None):
        self.env = env
        self.ik = ik if ik is not None else IKSolver()
        self._episode = None
        self.plan: Plan | None = None

    def _start_episode(self) -> None:
        self.ik.reset()
        plan = self.env.task.plan(self.env.data)
        for arm in ARMS:  # every arm trajectory starts at the home TCP pose with the gripper closed
            xyz, quat = self.ik.home_pose(arm)
            waypoints = plan.arm(arm)
            if not waypoints or waypoints[0].t != 0:
                waypoints.insert(0, Waypoint(0, xyz, quat, 0.0))
            turn = turn_in_place(waypoints)
            if turn is not None:
                waypoints.insert(1, turn)
        self.plan = plan
        self._episode = self.env.episode

    def _compensate_friction(self, q: np.ndarray) -> np.ndarray:
        """Push waist/shoulder/elbow targets past the friction deadband (frictionloss / kp, up to
        0.075 rad) so small moves near the end of a motion still happen."""
        q = q.copy()
        measured = self.env.data.qpos[:NUM_ARM_QPOS]
        for start in (0, 8):
            for j in range(start, start + 3):
                q[j] += np.clip(q[j] - measured[j], -self._deadband[j], self._deadband[j])
        return q

    @property
    def _deadband(self) -> np.ndarray:
        model = self.env.model
        dof = model.jnt_dofadr[:NUM_ARM_QPOS]
        return model.dof_frictionloss[dof] / np.maximum(model.actuator_gainprm[:NUM_ARM_QPOS, 0], 1e-9)

    def act(self, obs: dict | None = None) -> np.ndarray:
        if self._episode != self.env.episode:
            self._start_episode()
        # Target for the pose the sim should reach at the end of this step.
        t = self.env.t + 1
        self.env.task.refine_plan(self.env.data, self.plan, t)
        targets, grip = {}, {}
        for arm in ARMS:
            xyz, quat, gripper = interpolate(self.plan.arm(arm), t)
            targets[arm] = (xyz, quat)
            grip[arm] = gripper
        q = self.ik.solve(targets, dt=1.0 / self.env.fps)
        if self.env.task.friction_compensation:
            q = self._compensate_friction(q)
        action = np.concatenate([q[0:6], [grip["left"]], q[8 : NUM_ARM_QPOS - 2], [grip["right"]]])
        return action.astype(np.float32)


def make_expert(task: str, env: SimEnv) -> ScriptedExpert:
    """The scripted expert for `task`, driving `env` (which must be that task's env)."""
    if env.spec.name != task:
        raise ValueError(f"make_expert({task!r}) got an env for task {env.spec.name!r}")
    return ScriptedExpert(env)


def rollout_expert(
    task: str,
    seed: int,
    render: bool = False,
    env: SimEnv | None = None,
    expert: ScriptedExpert | None = None,
) -> tuple[np.ndarray, bool]:
    """Run the expert for max_steps from reset(seed). Returns (actions float32[T, 14], success)."""
    env = env if env is not None else make_env(task, render=render)
    expert = expert if expert is not None else make_expert(task, env)
    obs = env.reset(seed)
    actions = []
    for _ in range(env.max_steps):
        action = expert.act(obs)
        actions.append(action)
        obs = env.step(action)
    return np.stack(actions).astype(np.float32), env.success()


def replay(env: SimEnv, seed: int, actions: np.ndarray, on_step=None) -> bool:
    """Replay recorded actions from reset(seed); on_step(obs, action) sees each (obs, action) pair."""
    obs = env.reset(seed)
    for action in actions:
        if on_step is not None:
            on_step(obs, action)
        obs = env.step(action)
    return env.success()
