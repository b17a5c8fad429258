"""Serve latency: per-request p50/p90/p99 through `pvi-pipeline serve`, with the server's split.

    python bench/bench_serve.py                  # builds a tiny PVI run in a temp dir (~1 min), CPU
    python bench/bench_serve.py --run runs/pvi --device cuda --episodes 5 --max-steps 400

Starts `pvi-pipeline serve` as its own process (torch threads: --threads), runs closed-loop
MuJoCo rollouts here through `RemotePolicy` (frames sent only when the server wants them), and
prints one block of numbers measured in this run:
- request latency (the client's send -> reply wall time) p50 / p90 / p99 over every act request,
  over the planning ones (the queue was empty: encoders + VLM + sampling) and the queued ones;
- the server's split of the planning requests: decode (msgpack + the observation checks),
  encoders (window gather + V-JEPA2 / DINOv2), VLM, action head (state normalization, K Euler
  steps, unnormalize), and the rest of the round trip (packing, websocket, scheduling);
- the same rollouts in-process (`RunPolicy.plan_s`), after the server stopped, for the overhead.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).parent))


def start_server(run: Path, device: str, threads: int, action_steps: int) -> tuple[subprocess.Popen, str]:
    """`pvi-pipeline serve --port 0` in its own process; (process, URL) once it listens."""
    cmd = [sys.executable, "-m", "pvi_pipeline", "serve", "--run", str(run), "--port", "0"]
    cmd += [
        "--device",
        device,
        "--action-steps",
        str(action_steps),
        "--temporal-ensemble",
        "off",
    ]  # chunks as predicted
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    for line in proc.stdout:
        if line.startswith("serving "):
            return proc, line.split(" on ")[-1].strip()
    raise RuntimeError(f"pvi-pipeline serve exited with {proc.wait()} before listening")


def rollouts(policy, task: str, seeds: list[int], max_steps: int, image_size) -> None:
    from pvi_pipeline.evaluation.rollout import run_rollout
    from pvi_pipeline.sim import get_task, make_env

    env = make_env(task, image_size=image_size, render=True)
    for seed in seeds:
        run_rollout(env, policy, get_task(task), seed, max_steps)
    env.close()


def pct(values) -> str:
    p50, p90, p99 = np.percentile(np.asarray(values) * 1e3, [50, 90, 99])
    return f"{p50:7.2f} / {p90:7.2f} / {p99:7.2f}"


def main() -> None:
    import torch

    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, default=None, help="trained run (default: build a tiny one)")
    parser.add_argument("--task", default="transfer_cube")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--action-steps", type=int, default=8)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the server process")
    args = parser.parse_args()

    from bench_eval import build_tiny_run

    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.serve.client import RemotePolicy
    from pvi_pipeline.serve.wire import pack

    t0 = time.perf_counter()
    run = args.run or build_tiny_run(Path(tempfile.mkdtemp(prefix="bench_serve_")))
    seeds = [2**30 + 500 + i for i in range(args.episodes)]
    print(f"run: {run} (setup {time.perf_counter() - t0:.1f} s); {os.cpu_count()} CPUs; device {args.device}")

    proc, url = start_server(run, args.device, args.threads, args.action_steps)
    try:
        remote = RemotePolicy(url, record_timing=True)
        meta = remote.metadata
        image_size = tuple(meta["image_size"] or (96, 128))
        print(
            f"server {url}: {meta['run']} ({meta['method']}), encoders {meta['encoders']} + VLM, "
            f"{len(meta['views'])} cameras {image_size[0]}x{image_size[1]}, action_steps {meta['action_steps']}, "
            f"{args.threads} torch thread(s)"
        )
        rollouts(remote, args.task, seeds, args.max_steps, image_size)
        remote.client.close()
    finally:
        proc.terminate()
        proc.wait(timeout=60)

    rtt = [r for r, _, _ in remote.timings]
    planned = [(r, t) for r, t, p in remote.timings if p]
    queued = [r for r, _, p in remote.timings if not p]
    frame = np.zeros((*image_size, 3), np.uint8)
    state = np.zeros(meta["state_dim"], np.float32)
    with_frames = len(
        pack({"type": "act", "obs": {"state": state, "images": dict.fromkeys(meta["views"], frame)}})
    )
    without = len(pack({"type": "act", "obs": {"state": state}}))
    print(
        f"\n{len(rtt)} act requests over {args.episodes} rollouts of {args.max_steps} steps; "
        f"request bytes {with_frames} with frames, {without} without"
    )
    print("requests            | n     | latency p50 / p90 / p99 (ms)")
    print(f"all                 | {len(rtt):5d} | {pct(rtt)}")
    print(f"planning (chunk)    | {len(planned):5d} | {pct([r for r, _ in planned])}")
    print(f"queued (no plan)    | {len(queued):5d} | {pct(queued)}")

    print("\nplanning requests, server split | p50 / p90 / p99 (ms) | mean share of the round trip")
    total = sum(r for r, _ in planned)
    parts = {
        "decode + checks": [t["decode_s"] for _, t in planned],
        "encoders": [t["encoders_s"] for _, t in planned],
        "VLM": [t["vlm_s"] for _, t in planned],
        "action head": [t["action_head_s"] for _, t in planned],
        "transport + rest": [
            r - t["decode_s"] - t["encoders_s"] - t["vlm_s"] - t["action_head_s"] for r, t in planned
        ],
    }
    for name, values in parts.items():
        print(f"{name:31s} | {pct(values)} | {100 * sum(values) / total:5.1f} %")

    local = RunPolicy.from_run(run, action_steps=args.action_steps, device=args.device)
    rollouts(local, args.task, seeds, args.max_steps, image_size)
    print(
        f"\nin-process plans (RunPolicy.plan_s), same rollouts | {len(local.plan_s):5d} | {pct(local.plan_s)}"
    )


if __name__ == "__main__":
    main()
