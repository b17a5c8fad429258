"""Render cost per camera at a couple of image sizes and physics-only control steps/s.

python bench/bench_sim.py --task transfer_cube --steps 50
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from pvi_pipeline.schemas.keys import VIEWS  # noqa: E402
from pvi_pipeline.sim import make_env  # noqa: E402
from pvi_pipeline.sim.env import HOME_ACTION  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--sizes", nargs="*", default=["224x224", "240x320"])
    args = parser.parse_args()

    env = make_env(args.task, render=False)
    env.reset(0)
    start = time.perf_counter()
    for _ in range(args.steps * 10):
        env.step(HOME_ACTION)
    print(
        f"{args.task}: {args.steps * 10 / (time.perf_counter() - start):.0f} control steps/s (physics only)"
    )

    for size in args.sizes:
        height, width = (int(v) for v in size.split("x"))
        env = make_env(args.task, image_size=(height, width), render=True)
        env.reset(0)
        renderer = mujoco.Renderer(env.model, height, width)
        for view in VIEWS:
            renderer.update_scene(env.data, camera=view)
            renderer.render()  # warm-up
            start = time.perf_counter()
            for _ in range(args.steps):
                env.data.qpos[:6] += 1e-3  # a changing scene, as in an episode
                mujoco.mj_forward(env.model, env.data)
                renderer.update_scene(env.data, camera=view)
                renderer.render()
            print(f"{size} {view:16s} {(time.perf_counter() - start) / args.steps * 1e3:6.1f} ms/frame")
        renderer.close()
        env.close()


if __name__ == "__main__":
    main()
