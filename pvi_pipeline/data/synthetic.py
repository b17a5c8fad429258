"""Small synthetic LeRobot datasets for tests and benchmarks (no simulator needed).

Frames are smooth gradients with a moving square, so they compress like rendered scenes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pvi_pipeline.schemas.keys import ACTION_DIM, STATE_DIM, VIEWS


def smooth_frames(num: int, height: int, width: int, seed: int = 0) -> np.ndarray:
    """uint8 [num, H, W, 3]: colour gradients plus a moving bright 8x8 square."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 3)
    y = np.linspace(0, 1, height)[:, None]
    x = np.linspace(0, 1, width)[None, :]
    out = np.empty((num, height, width, 3), dtype=np.uint8)
    for t in range(num):
        for c in range(3):
            out[t, :, :, c] = (110 + 90 * np.sin(3 * x + 2 * y + phase[c] + 0.1 * t)).astype(np.uint8)
        r0 = (t * 2) % max(1, height - 8)
        c0 = (t * 3) % max(1, width - 8)
        out[t, r0 : r0 + 8, c0 : c0 + 8] = 240
    return out


def random_episode(num: int, views=VIEWS, image_size=(32, 48), seed: int = 0):
    """(frames {view: uint8 [T, H, W, 3]}, state float32 [T, 14], action float32 [T, 14])."""
    rng = np.random.default_rng(seed)
    frames = {v: smooth_frames(num, *image_size, seed=seed * 10 + i) for i, v in enumerate(views)}
    state = rng.normal(size=(num, STATE_DIM)).astype(np.float32)
    action = rng.normal(size=(num, ACTION_DIM)).astype(np.float32)
    return frames, state, action


def write_synthetic_dataset(
    root: str | Path,
    episodes: int = 2,
    length: int = 20,
    views=VIEWS,
    image_size=(32, 48),
    fps: int = 50,
    tasks=("synthetic task",),
    seed: int = 0,
) -> Path:
    """Write a v3.0 dataset of `episodes` random episodes (lengths length, length+1, ...)."""
    from pvi_pipeline.data.lerobot_writer import LeRobotWriter

    with LeRobotWriter(root, fps=fps, views=list(views), image_size=tuple(image_size)) as writer:
        for e in range(writer.num_episodes, episodes):
            frames, state, action = random_episode(length + e, views, image_size, seed=seed * 1000 + e)
            writer.add_episode(frames, state, action, task=tasks[e % len(tasks)], seed=seed * 1000 + e)
    return Path(root)
