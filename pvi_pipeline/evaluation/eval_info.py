"""`eval_info.json` in LeRobot's shape (`lerobot-eval`, reference lerobot_format.md §6.1).

Keys as LeRobot writes them: `per_episode` (+ `aggregated`) for a single task, and `per_task`
(`task_group`, `task_id`, `metrics`), `per_group` and `overall` for several; both shapes are
always written. Rewards: the tasks have no dense reward, so `sum_reward` and `max_reward` are the
sparse terminal reward (1.0 on success, else 0.0). Added fields are marked in the docstrings:
`task`, `steps`, `in_training_tasks`, Wilson intervals (`pc_success_ci95`, percent), the task's
`outcome` per episode and `outcome_rates` per task (each boolean outcome as k/n with its interval),
and `n_aborted` (rollouts stopped on a non-finite action, counted as failures) per task and overall
with `aborted` at the top: {"n", "of", "first": {"task", "episode_ix", "seed", "reason"} or None}.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa

from pvi_pipeline.atomic import write_json_atomic
from pvi_pipeline.evaluation.rollouts import parse_outcome
from pvi_pipeline.evaluation.wilson import wilson_interval

EVAL_INFO_FILE = "eval_info.json"


def _summary(rows: list[dict]) -> dict:
    n = len(rows)
    k = sum(bool(r["success"]) for r in rows)
    lo, hi = wilson_interval(k, n)
    rewards = [1.0 if r["success"] else 0.0 for r in rows]
    return {
        "avg_sum_reward": sum(rewards) / n if n else float("nan"),
        "avg_max_reward": sum(rewards) / n if n else float("nan"),
        "pc_success": 100.0 * k / n if n else float("nan"),
        "n_episodes": n,
        "n_success": k,  # added
        "n_aborted": sum(bool(r.get("aborted")) for r in rows),  # added
        "pc_success_ci95": [100.0 * lo, 100.0 * hi],  # added: Wilson score interval, percent
        "video_paths": [r["video"] for r in rows if r["video"]],
    }


def outcome_rates(outcomes: list[dict]) -> dict:
    """{key: {"n": k, "of": n, "pc": ..., "ci95": [lo, hi]}} for every outcome key whose value is a
    boolean in each of the rollouts (percent, Wilson 95 %)."""
    keys = [k for k in (outcomes[0] if outcomes else {}) if all(isinstance(o.get(k), bool) for o in outcomes)]
    rates = {}
    for key in keys:
        k, n = sum(o[key] for o in outcomes), len(outcomes)
        lo, hi = wilson_interval(k, n)
        rates[key] = {"n": k, "of": n, "pc": 100.0 * k / n, "ci95": [100.0 * lo, 100.0 * hi]}
    return rates


def aborted_summary(rows: list[dict]) -> dict:
    """How many rollouts were aborted (a diverged policy), and the first one's task, seed and
    reason (rows in table order: task order, then episode)."""
    aborted = [r for r in rows if r.get("aborted")]
    first = None
    if aborted:
        r = aborted[0]
        first = {
            "task": r["task"],
            "episode_ix": r["episode_ix"],
            "seed": r["seed"],
            "reason": r.get("abort_reason") or "non-finite action",
        }
    return {"n": len(aborted), "of": len(rows), "first": first}


def build_eval_info(table: pa.Table, task_groups: dict[str, str], eval_s: float) -> dict:
    """LeRobot eval_info dict from a rollouts table (see `rollouts.SCHEMA`).

    task_groups: task name -> family (LeRobot's `task_group`); eval_s: wall time of the eval.
    """
    rows = table.to_pylist()
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    per_episode = [
        {
            "episode_ix": r["episode_ix"],
            "task": r["task"],  # added
            "sum_reward": 1.0 if r["success"] else 0.0,
            "max_reward": 1.0 if r["success"] else 0.0,
            "success": bool(r["success"]),
            "seed": r["seed"],
            "steps": r["steps"],  # added
            "aborted": bool(r.get("aborted")),  # added
            "outcome": parse_outcome(r),  # added
        }
        for r in rows
    ]
    per_task = []
    for task in tasks:
        task_rows = [r for r in rows if r["task"] == task]
        metrics = {
            "sum_rewards": [1.0 if r["success"] else 0.0 for r in task_rows],
            "max_rewards": [1.0 if r["success"] else 0.0 for r in task_rows],
            "successes": [bool(r["success"]) for r in task_rows],
            "video_paths": [r["video"] for r in task_rows if r["video"]],
            **{k: v for k, v in _summary(task_rows).items() if k != "video_paths"},
            "in_training_tasks": bool(task_rows[0]["in_training_tasks"]),  # added
            "outcome_rates": outcome_rates([parse_outcome(r) for r in task_rows]),  # added
        }
        per_task.append({"task_group": task_groups.get(task, task), "task_id": task, "metrics": metrics})
    per_group = {}
    for group in dict.fromkeys(task_groups.get(t, t) for t in tasks):
        per_group[group] = _summary([r for r in rows if task_groups.get(r["task"], r["task"]) == group])
    overall = _summary(rows)
    overall["eval_s"] = eval_s
    overall["eval_ep_s"] = eval_s / len(rows) if rows else float("nan")
    aggregated = {
        k: overall[k] for k in ("avg_sum_reward", "avg_max_reward", "pc_success", "eval_s", "eval_ep_s")
    }
    return {
        "aborted": aborted_summary(rows),  # added
        "per_episode": per_episode,
        "aggregated": aggregated,
        "per_task": per_task,
        "per_group": per_group,
        "overall": overall,
    }


def write_eval_info(out_dir: str | Path, info: dict) -> Path:
    """Atomic write of `<out>/eval_info.json`."""
    path = Path(out_dir) / EVAL_INFO_FILE
    write_json_atomic(path, info)
    return path
