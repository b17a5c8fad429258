"""sim env: determinism per seed, observation shapes, action validation."""

import subprocess
import sys

import numpy as np
import pytest

from pvi_pipeline.schemas.keys import STATE_DIM, VIEWS
from pvi_pipeline.sim import make_env
from pvi_pipeline.sim.env import HOME_ACTION

SIZE = (48, 64)


@pytest.fixture(scope="module")
def env():
    env = make_env("transfer_cube", image_size=SIZE, render=True)
    yield env
    env.close()


def test_fps_and_observation_layout(env):
    obs = env.reset(0)
    assert env.fps == 50
    assert set(obs["images"]) == set(VIEWS)
    for view in VIEWS:
        image = obs["images"][view]
        assert image.shape == (*SIZE, 3) and image.dtype == np.uint8
        assert image.std() > 1.0, f"{view} rendered a blank image"
    assert obs["state"].shape == (STATE_DIM,) and obs["state"].dtype == np.float32
    assert obs["instruction"] == env.spec.instruction
    obs = env.step(HOME_ACTION)
    assert env.t == 1 and obs["state"].shape == (STATE_DIM,)


def test_same_seed_same_episode_start_and_images(env):
    first = env.reset(7)
    qpos = env.data.qpos.copy()
    for _ in range(5):
        env.step(HOME_ACTION)
    again = env.reset(7)
    np.testing.assert_array_equal(env.data.qpos, qpos)
    for view in VIEWS:
        np.testing.assert_array_equal(first["images"][view], again["images"][view])


def test_different_seeds_differ(env):
    env.reset(1)
    qpos1 = env.data.qpos.copy()
    env.reset(2)
    assert not np.array_equal(env.data.qpos, qpos1)


def test_render_false_has_no_images():
    env = make_env("transfer_cube", render=False)
    obs = env.reset(0)
    assert obs["images"] == {}


def test_bad_action_is_rejected(env):
    env.reset(0)
    with pytest.raises(ValueError, match="14"):
        env.step(np.zeros(13, dtype=np.float32))
    with pytest.raises(ValueError):
        env.step(np.full(14, np.nan, dtype=np.float32))


def test_envs_do_not_share_state():
    # gym-aloha keeps the object pose in a module global; two of our envs must not interfere.
    a, b = make_env("transfer_cube", render=False), make_env("transfer_cube", render=False)
    a.reset(3)
    b.reset(4)
    qa = a.data.qpos.copy()
    a.reset(3)
    np.testing.assert_array_equal(a.data.qpos, qa)
    assert not np.array_equal(a.data.qpos, b.data.qpos)


def test_renderer_left_open_exits_quietly():
    """A script that never closes its rendered env must not print mujoco's EGLError traceback
    at exit (the display is terminated before the renderer is collected)."""
    code = "from pvi_pipeline.sim import make_env; env = make_env('transfer_cube', image_size=(32, 32), render=True); env.reset(seed=0)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Exception ignored" not in proc.stderr, proc.stderr
