"""Which side does a policy pick on cued_pick? Memory, measured apart from grasping skill.

cued_pick's success needs two things: remembering the cued side (the lamp is dark when the arms
start) and a clean pick. A weak grasp hides the memory effect in the success rate, so this bench
re-runs a run's eval rollouts (same seeds, same chunking and sampler seeding as `pvi-pipeline
eval`, so the same actions) and records the side the policy went for: the first cube any finger
comes within REACH_M of. A policy without the cue in its input is at 50 % side accuracy at best
(the task's current-frame ceiling); one that remembers the cue goes above it.

    python bench/bench_cue_side.py --run none=/work/exp/runs/none-... --run pvi=/work/exp/runs/pvi-... \\
        --episodes 50 --seed 100000 --out /work/exp/cue_side.json

Prints a markdown table: side accuracy (k/n, Wilson 95 %), rollouts that reached no cube,
success (k/n) per run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pvi_pipeline.evaluation.seeds import rollout_seeds
from pvi_pipeline.evaluation.wilson import wilson_interval
from pvi_pipeline.sim.tasks.base import ARMS

REACH_M = 0.02  # a finger this close to a cube: the policy went for that cube


def chosen_sides(run: str, episodes: int, seed: int, action_steps: int = 8) -> list[dict]:
    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.sim import get_task, make_env
    from pvi_pipeline.sim.tasks.cued_pick import cube

    policy = RunPolicy.from_run(run, action_steps=action_steps, sample_steps=4)
    spec = get_task("cued_pick")
    rows = []
    env = make_env("cued_pick", image_size=tuple(_image_size(run)), render=True)
    try:
        for s in rollout_seeds(seed, episodes):
            obs = env.reset(s)
            policy.reset(env, spec, s)
            task, data = env.task, env.data
            fingers = task._all_fingers
            chosen, success = None, False
            for t in range(spec.max_steps):  # as evaluation.rollout.run_rollout steps it
                obs = env.step(policy.act(obs), render=policy.wants_frame(t + 1))
                if chosen is None:
                    chosen = next(
                        (side for side in ARMS if task.near(data, fingers, [cube(side)], REACH_M)), None
                    )
                if env.success():
                    success = True
                    break
            rows.append({"seed": s, "cue": task.cue, "chosen": chosen, "success": success})
            print(
                f"  {Path(run).name} seed {s}: cue {task.cue}, went for {chosen}, success {success}",
                flush=True,
            )
    finally:
        env.close()
    return rows


def _image_size(run: str) -> list[int]:
    from pvi_pipeline.evaluation.run_info import describe_run

    return list(describe_run(run).image_size)


def table(results: dict[str, list[dict]]) -> str:
    lines = [
        "| run | went for the cued side | 95 % Wilson | reached no cube | success |",
        "|---|---|---|---|---|",
    ]
    for name, rows in results.items():
        n = len(rows)
        right = sum(r["chosen"] == r["cue"] for r in rows)
        none = sum(r["chosen"] is None for r in rows)
        ok = sum(r["success"] for r in rows)
        lo, hi = wilson_interval(right, n)
        lines.append(
            f"| {name} | {right}/{n} ({100 * right / n:.0f} %) | [{100 * lo:.0f}, {100 * hi:.0f}] % | "
            f"{none}/{n} | {ok}/{n} ({100 * ok / n:.0f} %) |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR; repeat")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument(
        "--seed", type=int, default=100_000, help="the eval --seed (rollout seeds 2^30 + seed + i)"
    )
    ap.add_argument("--out", type=Path, default=None, help="JSON of every rollout")
    args = ap.parse_args()
    results = {}
    for item in args.run:
        name, run = item.split("=", 1)
        results[name] = chosen_sides(run, args.episodes, args.seed)
    md = table(results)
    if args.out:
        args.out.write_text(json.dumps({"args": vars(args) | {"out": str(args.out)}, "results": results,
                                        "table": md}, indent=2))  # fmt: skip
    print(md)


if __name__ == "__main__":
    main()
