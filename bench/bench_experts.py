"""Scripted-expert success per task over N seeds (no rendering), plus replay checks.

    python bench/bench_experts.py --seeds 50            # writes pvi_pipeline/sim/expert_success.json
    python bench/bench_experts.py --tasks transfer_cube --seeds 5 --no-write

For every seed: run the expert, then replay its recorded actions from a fresh reset and check the
replay succeeds too with bit-identical final qpos.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from pvi_pipeline.sim import list_tasks, make_env, make_expert, replay, rollout_expert  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "pvi_pipeline" / "sim" / "expert_success.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    results = json.loads(OUT.read_text()) if OUT.exists() else {}
    for task in args.tasks or list_tasks():
        env = make_env(task, render=False)
        expert = make_expert(task, env)
        successes, replays = 0, 0
        start = time.perf_counter()
        for seed in range(args.seeds):
            actions, ok = rollout_expert(task, seed, env=env, expert=expert)
            qpos = env.data.qpos.copy()
            successes += ok
            replay_ok = replay(env, seed, actions)
            replays += replay_ok == ok and np.array_equal(env.data.qpos, qpos)
        minutes = (time.perf_counter() - start) / 60
        rate = successes / args.seeds
        print(
            f"{task:18s} success {successes}/{args.seeds} ({rate:.0%})  replay identical {replays}/{args.seeds}  "
            f"{args.seeds / minutes:.0f} expert episodes/min (incl. replay)"
        )
        results[task] = {"success_rate": rate, "seeds": args.seeds, "replay_identical": replays / args.seeds}
    if not args.no_write:
        OUT.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
        print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
