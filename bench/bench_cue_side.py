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


class SideWatch:
    """Wraps a policy for `run_rollout`: before each action it notes the first cube a finger
    has come within REACH_M of (the env state after the previous step)."""

    def __init__(self, policy):
        self.policy = policy
        self.wants_frame = policy.wants_frame

    def reset(self, env, task, seed: int) -> None:
        self.env, self.chosen = env, None
        self.policy.reset(env, task, seed)

    def act(self, obs):
        from pvi_pipeline.sim.tasks.cued_pick import cube

        if self.chosen is None:
            task, data = self.env.task, self.env.data
            self.chosen = next(
                (s for s in ARMS if task.near(data, task._all_fingers, [cube(s)], REACH_M)), None
            )
        return self.policy.act(obs)


def chosen_sides(run: str, episodes: int, seed: int, action_steps: int = 8) -> list[dict]:
    from pvi_pipeline.evaluation.rollout import run_rollout
    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.sim import get_task, make_env

    watch = SideWatch(RunPolicy.from_run(run, action_steps=action_steps, sample_steps=4))
    spec = get_task("cued_pick")
    rows = []
    env = make_env("cued_pick", image_size=tuple(_image_size(run)), render=True)
    try:
        for s in rollout_seeds(seed, episodes):  # the eval's own rollout loop: the same actions
            result = run_rollout(env, watch, spec, s, spec.max_steps)
            rows.append({"seed": s, "cue": env.task.cue, "chosen": watch.chosen, "success": result.success})
            print(f"  {Path(run).name} seed {s}: cue {env.task.cue}, went for {watch.chosen}, "
                  f"success {result.success}", flush=True)  # fmt: skip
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
