"""Eval benchmarks: policy latency per chunk, an --action-steps sweep, rollouts/min with 1 vs 2 workers.

    python bench/bench_eval.py                      # builds a tiny run in a temp dir (~1 min)
    python bench/bench_eval.py --run runs/pvi --episodes 10 --max-steps 300

Prints one block of numbers measured in this run:
- latency per chunk: wall time of `RunPolicy.plan` (window gather + encoders + VLM + K=4 Euler
  sampling + unnormalize), median and p90 over the planning calls of a few rollouts;
- sweep over --action-steps 4/8/16: planning calls and wall time per rollout (and success, which
  is only meaningful for a trained --run);
- rollouts/min of the same eval with --workers 1 and --workers 2, and their ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def build_tiny_run(root: Path, image_size=(96, 128)) -> Path:
    """demos (1 short episode) -> extract (vjepa2-tiny + vlm-tiny) -> base -> pvi, a few steps each."""
    import numpy as np

    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.data.lerobot import LeRobotWriter
    from pvi_pipeline.schemas.keys import VIEWS
    from pvi_pipeline.schemas.run import TrainConfig
    from pvi_pipeline.sim import SimEnv, get_task, make_env, make_expert
    from pvi_pipeline.stages.extract import run as extract
    from pvi_pipeline.training.session import train

    task = "transfer_cube"
    env = make_env(task, image_size=image_size, render=True)
    expert = make_expert(task, env)
    obs = env.reset(0)
    frames, states, actions = {v: [] for v in VIEWS}, [], []
    for _ in range(60):
        for v in VIEWS:
            frames[v].append(obs["images"][v])
        states.append(obs["state"])
        actions.append(expert.act(obs))
        obs = env.step(actions[-1])
    with LeRobotWriter(root / "demos", fps=int(SimEnv.fps), views=list(VIEWS), image_size=image_size) as w:
        w.add_episode(
            {v: np.stack(f) for v, f in frames.items()},
            np.stack(states),
            np.stack(actions),
            task=get_task(task).instruction,
            seed=0,
            extra={"sim_task": task},
        )
    job = ExtractJob(
        datasets=[str(root / "demos")], out=str(root / "cache.zarr"), anchor_stride=4, torch_threads=1
    )
    extract(job, progress=False)
    for method, init, aux in (("base", None, []), ("pvi", str(root / "base"), ["vjepa2"])):
        train(
            TrainConfig(
                caches=[job.out],
                method=method,
                out=str(root / method),
                steps=4,
                batch_size=4,
                checkpoint_every=4,
                init=init,
                aux=aux,
                seed=0,
            ),
            progress=False,
            device="cpu",
        )
    return root / "pvi"


def timed_eval(out: Path, **kw) -> tuple[float, object, list[float]]:
    """(wall s, result, completion time of each rollout in s since the start)."""
    from pvi_pipeline.evaluation.config import EvalConfig
    from pvi_pipeline.evaluation.runner import run_eval

    start = time.perf_counter()
    done: list[float] = []
    result = run_eval(
        EvalConfig(out=str(out), progress=False, videos=0, **kw),
        on_record=lambda _: done.append(time.perf_counter() - start),
    )
    return time.perf_counter() - start, result, done


def main() -> None:
    import torch

    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=None, help="trained run (default: build a tiny one)")
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--episodes", type=int, default=2, help="rollouts per setting")
    parser.add_argument("--max-steps", type=int, default=64)
    parser.add_argument(
        "--worker-episodes", type=int, default=6, help="rollouts for the 1-vs-2 worker timing"
    )
    args = parser.parse_args()

    from pvi_pipeline.evaluation.runner import _WORKERS

    tmp = Path(tempfile.mkdtemp(prefix="bench_eval_"))
    t0 = time.perf_counter()
    run = args.run or build_tiny_run(tmp)
    print(f"run: {run} (setup {time.perf_counter() - t0:.1f} s); {os.cpu_count()} CPUs, torch threads 1")

    # 1) latency per chunk and 2) the action-steps sweep (in-process, so plan_s is readable).
    print("\naction_steps | plans/rollout | s/rollout | chunk latency median / p90 (ms) | success")
    for steps in (4, 8, 16):
        _WORKERS.clear()
        wall, result, _ = timed_eval(
            tmp / f"sweep{steps}",
            run=str(run),
            tasks=[args.task],
            episodes=args.episodes,
            max_steps=args.max_steps,
            action_steps=steps,
            seed=100,
        )
        policy = next(iter(_WORKERS.values())).policy
        lat = sorted(policy.plan_s)
        p90 = lat[min(len(lat) - 1, int(0.9 * len(lat)))]
        rate = result.eval_info["overall"]["pc_success"]
        print(
            f"{steps:12d} | {len(lat) / args.episodes:13.1f} | {wall / args.episodes:9.2f} | "
            f"{1e3 * statistics.median(lat):8.1f} / {1e3 * p90:6.1f}                  | {rate:.0f}%"
        )

    # 3) rollouts/min with 1 vs 2 local worker processes (same rollouts, same seeds).
    # Steady state: rollouts finished after each worker's first one, over the time they took,
    # so process start-up and policy loading (paid once per worker) are reported apart.
    total, steady = {}, {}
    for workers in (1, 2):
        wall, _, done = timed_eval(
            tmp / f"workers{workers}",
            run=str(run),
            tasks=[args.task],
            episodes=args.worker_episodes,
            max_steps=args.max_steps,
            workers=workers,
            seed=200,
        )
        total[workers] = 60.0 * args.worker_episodes / wall
        steady[workers] = 60.0 * (len(done) - workers) / (done[-1] - done[workers - 1])
        print(
            f"workers {workers}: {args.worker_episodes} rollouts in {wall:.1f} s = {total[workers]:.1f} rollouts/min "
            f"with start-up; steady state {steady[workers]:.1f} rollouts/min (first done at {done[0]:.1f} s)"
        )
    print(
        f"speedup 2 vs 1 workers: steady {steady[2] / steady[1]:.2f}x, with start-up {total[2] / total[1]:.2f}x "
        "(goal >= 1.8x on 2 free cores)"
    )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
