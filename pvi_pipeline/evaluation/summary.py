"""The lines `eval` prints before its progress bar: what is evaluated, on which seeds, against
which floor, and how much of it is left to run."""

from __future__ import annotations

from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE
from pvi_pipeline.sim.floors import chance_floor, format_floor


def eval_summary(cfg, facts: dict, to_run: int, already_done: int) -> str:
    if cfg.policy == "run":
        ck = facts.get("checkpoint") or {}
        what = f"run {cfg.run} (method {facts['method']}, checkpoint step {ck.get('step', '?')})"
        if cfg.server:
            what += f" served by {cfg.server}"
    else:
        what = f"sanity policy {cfg.policy}"
    first, last = cfg.seed, cfg.seed + cfg.episodes - 1
    seen = facts["in_training_tasks"]
    tasks = ", ".join(f"{t}{'' if seen[t] else ' (unseen in training)'}" for t in cfg.tasks)
    floors = "; ".join(f"{t} {format_floor(chance_floor(t))}" for t in cfg.tasks)
    h, w = facts["image_size"]
    where = f"{cfg.workers} worker{'s' if cfg.workers > 1 else ''}" if not cfg.scheduler else cfg.scheduler
    demos = facts["demo_seeds_checked"]
    lines = [
        f"eval {what} -> {cfg.out}",
        f"  tasks     {tasks}",
        f"  rollouts  {cfg.episodes} per task, seeds {EVAL_SEED_BASE + first}..{EVAL_SEED_BASE + last}"
        + (f" (checked disjoint from the run's {demos} demo seeds)" if demos else ""),
        f"  floor     {floors}  (zero / random / jitter policies pooled)",
    ]
    if cfg.policy == "run":
        lines.append(
            f"  policy    {cfg.action_steps} actions per chunk"
            + (
                f" (temporal ensemble m={cfg.temporal_ensemble:g})"
                if cfg.temporal_ensemble is not None
                else ""
            )
            + f", {cfg.sample_steps} sampler steps, "
            f"cameras {h}x{w}, device {cfg.device}"
        )
    lines.append(f"  work      {to_run} to run, {already_done} already done, on {where}")
    return "\n".join(lines)
