"""Shared pieces of the train tests: one small learnable LeRobot dataset extracted into a real cache
(built once per pytest session, whichever train test module asks first), a base run on it, and the
subprocess entry point."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from pvi_pipeline.schemas.keys import ACTION_DIM, STATE_DIM, VIEWS

ENTRY = Path(__file__).with_name("train_entry.py")

# Smallest sizes that still exercise the real path: 2 episodes (two units in the ledger, episode
# ends inside the action chunks), 24x32 images (the tiny encoders resize/crop them), 2-frame windows.
EPISODES, LENGTH, IMAGE_SIZE = 2, 20, (24, 32)

_shared: dict[str, Path] = {}  # one cache / base run per session, shared by every train test module


def write_learnable_dataset(
    root: Path, episodes: int = EPISODES, length: int = LENGTH, image_size=IMAGE_SIZE
) -> Path:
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
    import torch

    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import run

    threads = torch.get_num_threads()
    job = ExtractJob(datasets=[str(dataset)], out=str(out), encoders=list(encoders), vlm="vlm-tiny", frames=2)
    _, failed = run(job, progress=False)
    torch.set_num_threads(threads)  # extract sets its own count process-wide
    assert failed == 0
    return out


def shared_cache(tmp_path_factory) -> Path:
    """The session's train cache (vjepa2-tiny aux features, vlm-tiny embeddings)."""
    if "cache" not in _shared:
        root = tmp_path_factory.mktemp("train_cache")
        _shared["cache"] = extract_cache(write_learnable_dataset(root / "ds"), root / "cache.zarr")
    return _shared["cache"]


def shared_base_run(tmp_path_factory) -> Path:
    """A 2-step `base` run on the shared cache: the base every fine-tune test starts from."""
    if "base" not in _shared:
        from pvi_pipeline.schemas.run import TrainConfig
        from pvi_pipeline.training.session import train

        out = tmp_path_factory.mktemp("train_base") / "base"
        cfg = TrainConfig(
            caches=[str(shared_cache(tmp_path_factory))],
            method="base",
            out=str(out),
            steps=2,
            batch_size=4,
            checkpoint_every=2,
            torch_threads=1,
        )
        train(cfg, progress=False)
        _shared["base"] = out
    return _shared["base"]


def entry_cmd(*args: str) -> list[str]:
    return [sys.executable, str(ENTRY), *args]


def finetune_cfg(cache, out, **kw):
    """A 3-step PVI fine-tune config on `cache` (tests override fields with kw)."""
    from pvi_pipeline.schemas.run import TrainConfig

    base = dict(
        caches=[str(cache)],
        method="pvi",
        out=str(out),
        steps=3,
        batch_size=2,
        lr=1e-3,
        warmup_ratio=0.0,  # the default warmup makes step 1's LR 0: nothing would move
        checkpoint_every=3,
        log_every=1,
        seed=5,
        torch_threads=1,
    )
    return TrainConfig(**(base | kw))
