"""The ALOHA bimanual ViperX scene: gym-aloha's joint-controlled XML loaded with MjSpec, plus
our cameras, TCP sites and a fast renderer.

Nothing here touches gym-aloha's env module (its `BOX_POSE` is a process-wide global); only the
XML/STL assets are read. Facts and pitfalls: docs/reference/aloha_scenes.md.
"""

from __future__ import annotations

import atexit
import weakref
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
from gym_aloha.constants import ASSETS_DIR, START_ARM_POSE

from pvi_pipeline.schemas.keys import VIEWS

# The joint-position-controlled scene; its cube body is removed and each task adds its own objects.
BASE_XML = Path(ASSETS_DIR) / "bimanual_viperx_transfer_cube.xml"
ARMS = ("left", "right")
# qpos[:16]: per arm 6 joints + 2 finger slides. Task objects come after.
NUM_ARM_QPOS = 16
HOME_QPOS = np.asarray(START_ARM_POSE, dtype=np.float64)
# The point ACT's mocap welds hold, in gripper_link coordinates (between the fingertips).
TCP_POS = (0.1347, 0.0, -0.002)
TABLE_GEOM = "table"


def finger_geoms(arm: str) -> tuple[str, str]:
    return (f"vx300s_{arm}/10_left_gripper_finger", f"vx300s_{arm}/10_right_gripper_finger")


def tcp_site(arm: str) -> str:
    return f"{arm}_tcp"


def look_at_quat(pos, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """wxyz quaternion of a MuJoCo camera at `pos` looking at `target` (camera looks along -z)."""
    pos, target, up = (np.asarray(v, dtype=np.float64) for v in (pos, target, up))
    z = pos - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, z], axis=1).ravel())
    return quat


def _forward_wrist_quat(tilt_deg: float) -> np.ndarray:
    """Camera orientation in gripper_link: looking along +x (the fingers), pitched down by tilt."""
    a = np.deg2rad(tilt_deg)
    forward = np.array([np.cos(a), 0.0, -np.sin(a)])
    return look_at_quat(np.zeros(3), forward, up=(np.sin(a), 0.0, np.cos(a)))


# cam_high: above the far edge of the robots' shared workspace, looking down at its centre; much
# closer than gym-aloha's `top` (0.8 m, fovy 78, a 4 cm cube ~7 px wide at 224 px).
CAM_HIGH_POS = (0.0, 0.30, 0.52)
CAM_HIGH_TARGET = (0.0, 0.54, 0.0)
CAM_HIGH_FOVY = 64.0
# Forward wrist cameras (docs/reference/aloha_scenes.md §7.7): on gripper_link, 7 cm up, tilted 35 deg down, fovy 75.
WRIST_CAM_POS = (0.04, 0.0, 0.065)
WRIST_CAM_TILT_DEG = 30.0
WRIST_CAM_FOVY = 75.0


def load_base_spec() -> mujoco.MjSpec:
    """gym-aloha's joint-controlled bimanual scene without the cube, with our cameras and TCP sites."""
    spec = mujoco.MjSpec.from_file(str(BASE_XML))
    spec.delete(spec.body("box"))
    for key in list(spec.keys):  # the shipped keyframe has the cube's qpos
        spec.delete(key)
    # Render fix (docs/reference/aloha_scenes.md §1.2): shadows and MSAA cost ~9x on llvmpipe.
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    # The scene's znear (0.1 x extent = 0.17 m) clips the fingers in the wrist views.
    spec.visual.map.znear = 0.01
    spec.worldbody.add_camera(
        name="cam_high",
        pos=CAM_HIGH_POS,
        quat=look_at_quat(CAM_HIGH_POS, CAM_HIGH_TARGET),
        fovy=CAM_HIGH_FOVY,
    )
    wrist_quat = _forward_wrist_quat(WRIST_CAM_TILT_DEG)
    for arm in ARMS:
        gripper = spec.body(f"vx300s_{arm}/gripper_link")
        gripper.add_camera(name=f"cam_{arm}_wrist", pos=WRIST_CAM_POS, quat=wrist_quat, fovy=WRIST_CAM_FOVY)
        # The right arm's base is yawed 180 deg; yawing its TCP site back makes both sites share
        # one world convention (identity = fingers along +x for left, -x for right at home).
        quat = (1.0, 0.0, 0.0, 0.0) if arm == "left" else (0.0, 0.0, 0.0, 1.0)
        gripper.add_site(
            name=tcp_site(arm), pos=TCP_POS, quat=quat, size=(0.005, 0.005, 0.005), rgba=(0, 0, 0, 0)
        )
    return spec


def build_model(edit: Callable[[mujoco.MjSpec], None] | None = None, image_size=(240, 320)) -> mujoco.MjModel:
    """Compile the base scene after `edit(spec)` adds task bodies; the offscreen buffer fits image_size (H, W)."""
    spec = load_base_spec()
    if edit is not None:
        edit(spec)
    height, width = image_size
    spec.visual.global_.offheight = max(int(height), 480)
    spec.visual.global_.offwidth = max(int(width), 640)
    return spec.compile()


def add_box_body(
    spec: mujoco.MjSpec,
    name: str,
    half_size,
    rgba,
    mass: float,
    pos=(0.0, 0.0, 0.05),
    friction=(1.0, 0.005, 0.0001),
) -> mujoco.MjsBody:
    """A free box with explicit inertia (the scene's inertiagrouprange would otherwise give it none)."""
    hx, hy, hz = half_size
    inertia = mass / 3.0 * np.array([hy**2 + hz**2, hx**2 + hz**2, hx**2 + hy**2])
    body = spec.worldbody.add_body(
        name=name, pos=pos, explicitinertial=True, mass=mass, ipos=(0, 0, 0), inertia=inertia
    )
    body.add_freejoint(name=f"{name}_joint")
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=half_size,
        rgba=rgba,
        condim=4,
        solimp=(2, 1, 0.01, 0.5, 2),
        solref=(0.01, 1),
        friction=friction,
    )
    return body


class SceneRenderer:
    """Renders the three views with one reused mujoco.Renderer. render(data) -> {view: uint8[H, W, 3]}."""

    def __init__(self, model: mujoco.MjModel, image_size=(240, 320), views=VIEWS):
        height, width = image_size
        self.views = tuple(views)
        self.image_size = (int(height), int(width))
        self._renderer = mujoco.Renderer(model, height=int(height), width=int(width))
        _track(self)

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        images = {}
        for view in self.views:
            self._renderer.update_scene(data, camera=view)
            images[view] = self._renderer.render().copy()
        return images

    def close(self) -> None:
        self._renderer.close()


_OPEN: weakref.WeakSet[SceneRenderer] = weakref.WeakSet()
_EXIT_HOOK_REGISTERED = False


def _track(renderer: SceneRenderer) -> None:
    # mujoco's EGL backend terminates its display at exit, and a renderer garbage-collected after
    # that prints an EGLError traceback. Registered after the first context exists, this hook runs
    # before mujoco's (atexit is last in, first out) and closes what is still open.
    global _EXIT_HOOK_REGISTERED
    if not _EXIT_HOOK_REGISTERED:
        atexit.register(_close_open_renderers)
        _EXIT_HOOK_REGISTERED = True
    _OPEN.add(renderer)


def _close_open_renderers() -> None:
    for renderer in list(_OPEN):
        renderer.close()
