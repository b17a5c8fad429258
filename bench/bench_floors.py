"""Chance floor per task: how often the zero, random and jitter sanity policies "succeed".

    python bench/bench_floors.py                       # 100 seeds per policy, writes pvi_pipeline/sim/chance_floor.json
    python bench/bench_floors.py --tasks press_button --seeds 20 --no-write

Every rollout goes through the eval's own loop (`run_rollout`, unrendered, stopping at the first
success) with seeds 0..N-1. A trained policy's success rate means something only well above the
pooled floor's Wilson 95 % upper bound.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from pvi_pipeline.evaluation.policies import SANITY_POLICIES  # noqa: E402
from pvi_pipeline.evaluation.rollout import run_rollout  # noqa: E402
from pvi_pipeline.evaluation.wilson import wilson_interval  # noqa: E402
from pvi_pipeline.sim import get_task, list_tasks, make_env  # noqa: E402
from pvi_pipeline.sim.floors import FLOOR_FILE, FLOOR_POLICIES  # noqa: E402


def measure(task: str, policy_name: str, seeds: int) -> list[int]:
    """The seeds on which `policy_name` scores a success on `task`."""
    env, spec = make_env(task, render=False), get_task(task)
    policy = SANITY_POLICIES[policy_name]()
    return [seed for seed in range(seeds) if run_rollout(env, policy, spec, seed, spec.max_steps).success]


def floor_entry(per_policy: dict[str, list[int]], seeds: int) -> dict:
    successes = sum(len(won) for won in per_policy.values())
    rollouts = seeds * len(per_policy)
    return {
        "policies": {
            name: {"successes": len(won), "rollouts": seeds, "success_seeds": won}
            for name, won in per_policy.items()
        },
        "successes": successes,
        "rollouts": rollouts,
        "wilson95_upper": wilson_interval(successes, rollouts)[1],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--policies", nargs="*", default=list(FLOOR_POLICIES))
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    results = json.loads(FLOOR_FILE.read_text()) if FLOOR_FILE.exists() else {}
    for task in args.tasks or list_tasks():
        start = time.perf_counter()
        per_policy = {name: measure(task, name, args.seeds) for name in args.policies}
        entry = floor_entry(per_policy, args.seeds)
        counts = "  ".join(f"{n} {len(w)}/{args.seeds} {w}" for n, w in per_policy.items())
        print(
            f"{task:16s} {counts}  pooled {entry['successes']}/{entry['rollouts']} "
            f"(<= {100 * entry['wilson95_upper']:.1f} %)  {time.perf_counter() - start:.0f} s",
            flush=True,
        )
        results[task] = entry
    if not args.no_write:
        FLOOR_FILE.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
        print(f"wrote {FLOOR_FILE}")


if __name__ == "__main__":
    main()
