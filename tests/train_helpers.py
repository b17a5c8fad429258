"""Shared fixtures for the train tests: a small learnable LeRobot dataset extracted into a real cache."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from pvi_pipeline.schemas.keys import ACTION_DIM, STATE_DIM, VIEWS

ENTRY = Path(__file__).with_name("train_entry.py")


def write_learnable_dataset(root: Path, episodes: int = 3, length: int = 24, image_size=(32, 48)) -> Path:
    """Smooth joint trajectories: the action is the next state, so the head can learn it."""
    from pvi_pipeline.data.lerobot_writer import LeRobotWriter
    from pvi_pipeline.data.synthetic import smooth_frames

    with LeRobotWriter(root, fps=50, views=list(VIEWS), image_size=tuple(image_size)) as writer:
        for e in range(episodes):
            rng = np.random.default_rng(e)
            n = length + e
            phase = rng.uniform(0, 2 * np.pi, STATE_DIM)
            t = np.arange(n + 1)[:, None] * 0.08
            traj = (0.8 * np.sin(t + phase)).astype(np.float32)
            frames = {v: smooth_frames(n, *image_size, seed=10 * e + i) for i, v in enumerate(VIEWS)}
            writer.add_episode(frames, traj[:n], traj[1 : n + 1, :ACTION_DIM], task="follow", seed=e)
    return root


def extract_cache(dataset: Path, out: Path, encoders=("vjepa2-tiny",)) -> Path:
    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import run

    job = ExtractJob(datasets=[str(dataset)], out=str(out), encoders=list(encoders), vlm="vlm-tiny", frames=2)
    _, failed = run(job, progress=False)
    assert failed == 0
    return out


def entry_cmd(*args: str) -> list[str]:
    return [sys.executable, str(ENTRY), *args]
