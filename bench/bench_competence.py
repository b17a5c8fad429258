"""Closed-loop competence of base policies, against each task's chance floor, through the real CLI.

Per task: `demos` -> `extract` (VLM features only: a base policy reads nothing else) -> base runs
on the same cache, one per mode (MODES: low-dim reads the true object poses, vision and vision-est
only the cameras) -> `eval` of each on held-out seeds. Every stage is the command a user types, so
a killed run continues where it stopped when re-run with the same arguments.

    python bench/bench_competence.py --out competence_out            # the docs/results.md table
    python bench/bench_competence.py --out /tmp/c --episodes 10 --steps 200 --rollouts 5   # smoke
    python bench/bench_competence.py --out c --tasks press_button --modes vision-est --steps 6000 \
        --anchor-stride 2 --seed 1 --eval-seed 100000     # one row of docs/results.md §2

Writes OUT/competence.json and OUT/competence.md (the table with Wilson intervals, the floor beside
every row, and each stage's wall time) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from pvi_pipeline.evaluation.config import DEFAULT_TEMPORAL_ENSEMBLE, ENSEMBLE_ACTION_STEPS
from pvi_pipeline.evaluation.wilson import wilson_interval
from pvi_pipeline.sim.floors import chance_floor, format_floor

# low-dim: proprio + the true object poses; vision: proprio + the cached VLM tokens; vision-est:
# the same inputs, the head estimating the object poses from the tokens (privileged supervision in
# training only) with learned token positions: the best vision recipe of docs/results.md §2.
MODES = {
    "low-dim": ["--env-state"],
    "vision": [],
    "vision-est": ["--estimate-env-state", "--vl-positions", "--env-estimator", "flat"],
}
# press_button chooses its arm at the first anchors, where both arms are at home: oversample them.
FOCUS = {"press_button": ["--focus-frames", "0:4", "--focus-repeat", "16"]}


def cli(*argv: str) -> float:
    """Run one pvi-pipeline command; returns its wall time (s)."""
    print("$ pvi-pipeline " + " ".join(argv), flush=True)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pvi_pipeline", *argv], check=True)
    return time.perf_counter() - start


def success(eval_dir: Path, task: str) -> tuple[int, int]:
    info = json.loads((eval_dir / "eval_info.json").read_text())
    (entry,) = [t for t in info["per_task"] if t["task_id"] == task]
    return entry["metrics"]["n_success"], entry["metrics"]["n_episodes"]


def run_task(task: str, args, out: Path) -> list[dict]:
    data, cache = out / "datasets" / task, out / "caches" / f"{task}.zarr"
    wall = {
        "demos": cli("demos", "--task", task, "--episodes", str(args.episodes), "--seed", "0",
                     "--image-size", args.image_size, "--out", str(data)),
        "extract": cli("extract", "--dataset", str(data), "--out", str(cache), "--vlm", "vlm-tiny",
                       "--anchor-stride", str(args.anchor_stride)),
    }  # fmt: skip
    rows = []
    for mode, flags in MODES.items():
        if mode not in args.modes.split(","):  # not a substring test: "vision" is in "vision-est"
            continue
        name = f"{task}-{mode}" + (f"-s{args.seed}" if args.seed else "")
        run, ev = out / "runs" / name, out / "evals" / f"{name}{eval_suffix(args)}"
        if mode == "vision-est":
            flags = flags + FOCUS.get(task, [])
        train_s = cli("train", "--cache", str(cache), "--method", "base", "--out", str(run), *flags,
                      "--steps", str(args.steps), "--batch-size", str(args.batch_size), "--lr", str(args.lr),
                      "--checkpoint-every", str(args.steps), "--seed", str(args.seed), "--threads", str(args.threads),
                      *(["--resume"] if run.exists() else []))  # fmt: skip
        eval_s = cli("eval", "--run", str(run), "--task", task, "--episodes", str(args.rollouts), "--seed", str(args.eval_seed),
                     "--workers", str(args.workers), "--videos", "2", "--out", str(ev),
                     "--action-steps", str(args.action_steps),
                     "--temporal-ensemble", str(args.temporal_ensemble) if args.temporal_ensemble else "off")  # fmt: skip
        k, n = success(ev, task)
        lo, hi = wilson_interval(k, n)
        rows.append({
            "task": task, "mode": mode, "successes": k, "rollouts": n, "wilson95": [lo, hi],
            "floor": chance_floor(task), "wall_s": {**wall, "train": train_s, "eval": eval_s},
            "run": str(run), "eval": str(ev), "exec": exec_label(args),
        })  # fmt: skip
    return rows


def eval_suffix(args) -> str:
    # The first tables were evaluated at 8 steps without averaging, into evals/TASK-MODE: another
    # setting gets its own folder, so a re-run never mixes rollouts of two settings.
    if args.action_steps == 8 and not args.temporal_ensemble and not args.eval_seed:
        return ""
    suffix = f"-a{args.action_steps}" + (f"-te{args.temporal_ensemble:g}" if args.temporal_ensemble else "")
    return suffix + (f"-e{args.eval_seed}" if args.eval_seed else "")


def exec_label(args) -> str:
    te = f", ensembled (m={args.temporal_ensemble:g})" if args.temporal_ensemble else ""
    return f"{args.action_steps} steps{te}"


def merge_rows(path: Path, rows: list[dict]) -> list[dict]:
    """The rows of earlier invocations on the same --out, with this one's replacing any of the
    same task, mode and chunk execution (an eval at 8 steps and one ensembled both stay)."""
    old = json.loads(path.read_text())["rows"] if path.is_file() else []
    for r in old:  # rows written before the column existed were all evaluated at 8 steps
        r.setdefault("exec", "8 steps")
    key = lambda r: (r["task"], r["mode"], r["exec"], setting(r, "seed"), setting(r, "eval_seed"))  # noqa: E731
    new = {key(r) for r in rows}
    return [r for r in old if key(r) not in new] + rows


def setting(row: dict, name: str) -> int:
    """A row's command-line setting; rows written before --seed and --eval-seed existed used 0."""
    return row.get("args", {}).get(name, 0)


def table(rows: list[dict]) -> str:
    lines = [
        "| task | policy | chunk execution; eval seeds | success | 95 % Wilson | chance floor (zero+random+jitter) | "
        "above floor | wall s (demos / extract / train / eval) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = r["wilson95"]
        floor = r["floor"]
        above = "n/a" if floor is None else ("yes" if lo > floor["wilson95_upper"] else "no")
        w = r["wall_s"]
        lines.append(
            f"| {r['task']} | base, {r['mode']} ({setting(r, 'steps')} steps, seed {setting(r, 'seed')}) | "
            f"{r['exec']}; seeds 2^30+{setting(r, 'eval_seed')}… | {r['successes']}/{r['rollouts']} "
            f"({100 * r['successes'] / r['rollouts']:.0f} %) | [{100 * lo:.0f}, {100 * hi:.0f}] % | "
            f"{format_floor(floor)} | {above} | "
            f"{w['demos']:.0f} / {w['extract']:.0f} / {w['train']:.0f} / {w['eval']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("competence_out"))
    ap.add_argument("--tasks", default="press_button,transfer_cube")
    ap.add_argument("--modes", default="low-dim,vision,vision-est")
    ap.add_argument("--episodes", type=int, default=100, help="demos per task")
    ap.add_argument("--image-size", default="96x128")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0, help="training seed (a run folder per seed)")
    ap.add_argument(
        "--eval-seed", type=int, default=0,
        help="eval's base seed: rollouts use 2^30 + SEED + k, never a demo seed",
    )  # fmt: skip
    ap.add_argument("--anchor-stride", type=int, default=1, help="extract: one sample every K frames")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--rollouts", type=int, default=50)
    ap.add_argument("--workers", type=int, default=1, help="eval worker processes")
    ap.add_argument(
        "--action-steps", type=int, default=ENSEMBLE_ACTION_STEPS, help="eval: actions executed per chunk"
    )
    ap.add_argument(
        "--temporal-ensemble", type=float, default=DEFAULT_TEMPORAL_ENSEMBLE,
        help="eval: ACT's averaging of overlapping chunks (0: off); 4 steps + 0.01 lifted every "
        "policy it was tried on (docs/results.md)",
    )  # fmt: skip
    ap.add_argument(
        "--threads", type=int, default=1,
        help="torch threads of train (1: a tiny head gains little from 2, and loses 10x+ when another job shares the cores)",
    )  # fmt: skip
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [row for task in args.tasks.split(",") for row in run_task(task, args, args.out)]
    for row in rows:
        row["args"] = vars(args) | {"out": str(args.out)}
    rows = merge_rows(args.out / "competence.json", rows)
    (args.out / "competence.json").write_text(json.dumps({"rows": rows}, indent=2))
    md = table(rows)
    (args.out / "competence.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()
