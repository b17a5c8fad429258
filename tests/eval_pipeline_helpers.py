"""Small real artifacts for the eval tests: a recorded dataset, its feature cache, trained runs.

Real stages at tiny sizes: a short expert episode rendered at 48x64 and written as a LeRobot
dataset (h264 mp4s), `extract` with the tiny encoders and VLM, `train` for a few steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

IMAGE_SIZE = (48, 64)
TASK = "transfer_cube"
DEMO_SEED = 3


def make_dataset(root: Path, steps: int = 40, task: str = TASK, seed: int = DEMO_SEED) -> Path:
    """One expert episode of `steps` frames, recorded exactly as `pvi-pipeline demos` records."""
    from pvi_pipeline.data.lerobot import LeRobotWriter
    from pvi_pipeline.schemas.keys import VIEWS
    from pvi_pipeline.sim import SimEnv, get_task, make_env, make_expert

    env = make_env(task, image_size=IMAGE_SIZE, render=True)
    expert = make_expert(task, env)
    obs = env.reset(seed)
    frames: dict[str, list] = {v: [] for v in VIEWS}
    states, actions = [], []
    for _ in range(steps):
        for v in VIEWS:
            frames[v].append(obs["images"][v])
        states.append(obs["state"])
        actions.append(expert.act(obs))
        obs = env.step(actions[-1])
    env.close()
    out = root / "demos"
    with LeRobotWriter(out, fps=int(SimEnv.fps), views=list(VIEWS), image_size=IMAGE_SIZE) as writer:
        writer.add_episode(
            {v: np.stack(f) for v, f in frames.items()},
            np.stack(states).astype(np.float32),
            np.stack(actions).astype(np.float32),
            task=get_task(task).instruction,
            seed=seed,
            extra={"sim_task": task},
        )
    return out


def make_cache(
    dataset: Path,
    root: Path,
    anchor_stride: int = 1,
    encoders=("vjepa2-tiny",),
    batch_size: int = 16,
    name="cache",
    storage: str = "",
) -> Path:
    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import run

    job = ExtractJob(
        datasets=[str(dataset)],
        out=str(root / f"{name}.zarr"),
        encoders=list(encoders),
        vlm="vlm-tiny",
        anchor_stride=anchor_stride,
        torch_threads=1,
        batch_size=batch_size,
        storage=storage,
    )
    _, failed = run(job, progress=False)
    assert failed == 0
    return Path(job.out)


def make_run(
    cache: Path, root: Path, method: str, init: Path | None = None, steps: int = 4, aux=(), name: str = ""
) -> Path:
    from pvi_pipeline.schemas.run import TrainConfig
    from pvi_pipeline.training.session import train

    cfg = TrainConfig(
        caches=[str(cache)],
        method=method,
        out=str(root / (name or f"run-{method}")),
        steps=steps,
        batch_size=4,
        checkpoint_every=steps,
        log_every=1,
        init=str(init) if init else None,
        aux=list(aux),
        seed=0,
    )
    train(cfg, progress=False, device="cpu")
    return Path(cfg.out)
