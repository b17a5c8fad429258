"""`pvi-pipeline experiment NAME`: one of the paper's studies, end to end, resumable.

An experiment is planned into CLI steps (demos → extract → train base → fine-tunes → evals →
report). Each step is the same command a user would type, run in-process, so an experiment is
exactly as resumable as the stages: re-running continues every stage where it stopped.
Artifacts are keyed by the hash of the settings that produce them, under one root, so studies
that share a dataset, cache or base run reuse it instead of recomputing.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import typer

from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation.config import DEFAULT_ACTION_STEPS
from pvi_pipeline.schemas.experiment import ExperimentConfig, ExtractConfig, RunConfig
from pvi_pipeline.schemas.run import AUX_METHODS


def builtin_experiments() -> dict[str, Path]:
    folder = resources.files("pvi_pipeline") / "experiments"
    return {Path(p.name).stem: Path(str(p)) for p in folder.iterdir() if p.name.endswith(".json")}


def load_experiment(name_or_path: str) -> ExperimentConfig:
    path = Path(name_or_path)
    if not path.suffix:
        known = builtin_experiments()
        if name_or_path not in known:
            raise UserError(
                f"unknown experiment {name_or_path!r}; built-in: {', '.join(sorted(known))}, or pass a .json file"
            )
        path = known[name_or_path]
    if not path.exists():
        raise UserError(f"{path}: experiment config not found")
    try:
        return ExperimentConfig.load(path)
    except ValueError as err:
        raise UserError(f"{path}: invalid experiment config: {err}") from err


def _hash(*parts: str) -> str:
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:10]


@dataclass
class Step:
    """One CLI invocation of the plan."""

    title: str
    argv: list[str]
    output: Path


@dataclass
class Plan:
    steps: list[Step] = field(default_factory=list)
    evals: dict[str, Path] = field(default_factory=dict)  # run name -> eval dir
    report: Path | None = None

    def add(self, step: Step) -> Path:
        # Studies share artifacts: a step whose output another step already makes is planned once.
        if all(s.output != step.output for s in self.steps):
            self.steps.append(step)
        return step.output


def plan_experiment(cfg: ExperimentConfig, root: Path, scheduler: str | None = None) -> Plan:
    """Turn an experiment config into the ordered CLI steps that produce it under `root`."""
    plan = Plan()
    demos = cfg.demos
    demos_key = _demos_key(demos)
    dataset = root / "datasets" / f"demos-{demos_key}"
    task_flags = [a for t in demos.tasks for a in ("--task", t)]
    plan.add(
        Step(
            "demos",
            [
                "demos",
                *task_flags,
                "--episodes",
                str(demos.episodes),
                "--seed",
                str(demos.seed),
                "--image-size",
                demos.image_size,
                "--out",
                str(dataset),
            ],
            dataset,
        )
    )
    sched = ["--scheduler", scheduler] if scheduler else []

    def cache_for(ex: ExtractConfig) -> Path:
        cache = root / "caches" / f"cache-{_hash(demos_key, ex.key())}.zarr"
        enc_flags = [a for e in ex.encoders for a in ("--encoder", e)]
        return plan.add(
            Step(
                "extract",
                [
                    "extract",
                    "--dataset",
                    str(dataset),
                    "--out",
                    str(cache),
                    *enc_flags,
                    "--vlm",
                    ex.vlm,
                    "--frames",
                    str(ex.frames),
                    "--anchor-stride",
                    str(ex.anchor_stride),
                    *sched,
                ],
                cache,
            )
        )

    def train_flags(tc) -> list[str]:
        flags = ["--steps", str(tc.steps), "--batch-size", str(tc.batch_size), "--lr", str(tc.lr)]
        flags += ["--preset", tc.preset, "--seed", str(tc.seed)]
        if tc.focus_frames:
            start, end = tc.focus_frames
            flags += ["--focus-frames", f"{start}:{end}", "--focus-repeat", str(tc.focus_repeat)]
        flags += ["--vl-positions"] if tc.vl_positions else []
        flags += ["--estimate-env-state"] if tc.estimate_env_state else []
        flags += ["--env-estimator", tc.env_estimator] if tc.env_estimator != "attention" else []
        return flags + (["--env-state"] if tc.env_state else [])

    def base_for(cache: Path) -> Path:
        run = root / "runs" / f"base-{_hash(str(cache), cfg.base.key())}"
        return plan.add(
            Step(
                "train base",
                [
                    "train",
                    "--cache",
                    str(cache),
                    "--method",
                    "base",
                    "--out",
                    str(run),
                    *train_flags(cfg.base),
                ],
                run,
            )
        )

    eval_tasks = cfg.eval.tasks or demos.tasks
    # The base policy sees only VLM embeddings, state and action, which every cache of this demo
    # set shares: one base run serves all fine-tunes, whatever their aux encoders or frames.
    base = base_for(cache_for(cfg.extract))
    for run_cfg in cfg.runs:
        cache = cache_for(cfg.extract_for(run_cfg))
        finetune = cfg.finetune_for(run_cfg)
        run = root / "runs" / f"{run_cfg.method}-{_hash(str(base), finetune.key(), _run_key(run_cfg))}"
        argv = [
            "train",
            "--cache",
            str(cache),
            "--method",
            run_cfg.method,
            "--init",
            str(base),
            "--out",
            str(run),
            *train_flags(finetune),
        ]
        argv += [a for x in run_cfg.aux for a in ("--aux", x)]
        if not run_cfg.zero_init:
            argv.append("--no-zero-init")
        if run_cfg.freeze_projector:
            argv.append("--freeze-projector")
        if run_cfg.method in AUX_METHODS:
            argv.append("--aux-positions" if run_cfg.positions else "--plain-projector")
        plan.add(Step(f"train {run_cfg.name}", argv, run))

        ev = cfg.eval
        out = root / "evals" / f"{run.name}-{ev.key()}"
        eargv = [
            "eval",
            "--run",
            str(run),
            "--task",
            ",".join(eval_tasks),
            "--episodes",
            str(ev.episodes),
            "--seed",
            str(ev.seed),
            "--workers",
            str(ev.workers),
            "--videos",
            str(ev.videos),
            "--out",
            str(out),
            *sched,
        ]
        # Unset execution fields mean what they meant when the earlier studies were keyed (8
        # steps as predicted), not `eval`'s later default: their folders resume unchanged.
        te = "off" if ev.temporal_ensemble is None else str(ev.temporal_ensemble)
        eargv += ["--action-steps", str(ev.action_steps or DEFAULT_ACTION_STEPS), "--temporal-ensemble", te]
        if ev.max_steps:
            eargv += ["--max-steps", str(ev.max_steps)]
        plan.evals[run_cfg.name] = plan.add(Step(f"eval {run_cfg.name}", eargv, out))

    # The report labels each column by its folder name: link the evals under the run names.
    exp_dir = root / "experiments" / cfg.name
    plan.report = exp_dir / "report"
    links = [exp_dir / "evals" / name for name in plan.evals]
    plan.steps.append(
        Step(
            "report",
            ["report", *map(str, links), "--out", str(plan.report), "--baseline", cfg.baseline],
            plan.report,
        )
    )
    return plan


def _demos_key(demos) -> str:
    """The demos settings' key, and the revision of every task past its first (a changed task
    records new demos; unchanged tasks keep their datasets' names)."""
    from pvi_pipeline.sim import get_task

    revisions = {t: get_task(t).revision for t in demos.tasks if get_task(t).revision}
    return _hash(demos.key(), json.dumps(revisions, sort_keys=True)) if revisions else demos.key()


def _run_key(run: RunConfig) -> str:
    # A run's seed is keyed through its fine-tune settings: a row with seed 1 is the run an
    # experiment with finetune.seed 1 trains, and shares its folder.
    return json.dumps(run.key_settings(exclude=frozenset({"name", "seed"})), sort_keys=True)


def _link_evals(plan: Plan, exp_dir: Path) -> None:
    links = exp_dir / "evals"
    links.mkdir(parents=True, exist_ok=True)
    for name, target in plan.evals.items():
        link = links / name
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(Path("..", "..", "..", "evals", target.name))


def run_cli(argv: list[str]) -> None:
    """Run one `pvi-pipeline` command in this process, exactly as typed on the command line.

    Errors propagate as they are (UserError, PartialFailure, Preempted); a step that ends with a
    non-zero exit code of its own (typer.Exit) stops the plan too: later steps must not run on a
    partial result."""
    from pvi_pipeline.cli import app
    from pvi_pipeline.errors import PartialFailure

    rc = typer.main.get_command(app).main(args=argv, prog_name="pvi-pipeline", standalone_mode=False)
    if isinstance(rc, int) and rc != 0:
        raise PartialFailure(
            f"`pvi-pipeline {' '.join(argv)}` exited with code {rc}; the later steps did not run"
        )


def _argv_now(step: Step, train_device: str = "cpu") -> list[str]:
    argv = list(step.argv)
    if argv[0] == "train":
        # where training runs is not a setting of the result (it is not in the run's key)
        argv += ["--device", train_device]
        if step.output.exists():
            argv.append("--resume")  # a run dir left by an earlier (possibly killed) attempt
    return argv


def _is_finetune(step: Step) -> bool:
    return step.argv[0] == "train" and "--init" in step.argv


def run_plan(
    plan: Plan, cfg: ExperimentConfig, root: Path, scheduler: str | None = None, train_device: str = "cpu"
) -> None:
    """Run the steps in order. With a Dask scheduler, the fine-tunes (independent of each other
    once the base run exists) run concurrently on the cluster; extract and eval spread their own
    work units over it through their `--scheduler` flag."""
    exp_dir = root / "experiments" / cfg.name
    exp_dir.mkdir(parents=True, exist_ok=True)
    (exp_dir / "experiment.json").write_text(cfg.model_dump_json(indent=2))
    (exp_dir / "plan.txt").write_text(
        "\n".join("pvi-pipeline " + " ".join(s.argv) for s in plan.steps) + "\n"
    )
    steps = list(plan.steps)
    i = 0
    while i < len(steps):
        step = steps[i]
        if scheduler and _is_finetune(step):
            batch = [s for s in steps[i:] if _is_finetune(s)]
            _run_on_cluster(batch, scheduler, train_device)
            steps = [s for s in steps if s not in batch[1:]]
        else:
            argv = _argv_now(step, train_device)
            if argv[0] == "report":
                _link_evals(plan, exp_dir)
            typer.secho(f"[{i + 1}/{len(steps)}] {step.title}: pvi-pipeline {' '.join(argv)}", bold=True)
            t0 = time.perf_counter()
            run_cli(argv)
            typer.echo(f"  done in {time.perf_counter() - t0:.1f} s -> {step.output}")
        i += 1


def _run_on_cluster(batch: list[Step], scheduler: str, train_device: str) -> None:
    from distributed import Client

    argvs = [_argv_now(s, train_device) for s in batch]
    for argv in argvs:
        typer.secho(f"[dask] pvi-pipeline {' '.join(argv)}", bold=True)
    t0 = time.perf_counter()
    with Client(scheduler) as client:
        client.gather(client.map(run_cli, argvs, pure=False))
    typer.echo(f"  {len(batch)} fine-tunes done on the cluster in {time.perf_counter() - t0:.1f} s")


def command(
    name: str = typer.Argument(
        ...,
        help=f"Built-in study ({', '.join(sorted(builtin_experiments()))}) or a .json config.",
    ),
    out: Path = typer.Option(
        Path("experiments_out"),
        "--out",
        help="Root folder shared by all studies: datasets, caches and runs are reused across them.",
    ),
    scale: float = typer.Option(
        1.0, "--scale", help="Multiply demos per task, training steps and rollouts by this factor."
    ),
    scheduler: str = typer.Option(
        None,
        "--scheduler",
        help="Dask scheduler address (tcp://HOST:PORT): extract and eval units and the fine-tunes run on the cluster.",
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the planned commands and exit."),
    train_device: str = typer.Option(
        "cpu", "--train-device", help="Device of the train steps (train --device): cpu, cuda, cuda:N."
    ),
) -> None:
    """Run one of the paper's studies at a chosen scale, reusing every artifact it can.

    Each step is an ordinary pvi-pipeline command (printed as it runs, and saved to
    OUT/experiments/NAME/plan.txt); re-running the same experiment continues where it stopped.
    The report lands in OUT/experiments/NAME/report/.
    """
    from pvi_pipeline.paths import check_out_folder

    check_out_folder(out, "the experiments' artifacts", writable=not dry_run)
    cfg = load_experiment(name).scaled(scale)
    plan = plan_experiment(cfg, out, scheduler)
    if dry_run:
        for s in plan.steps:
            typer.echo("pvi-pipeline " + " ".join(s.argv))
        return
    from pvi_pipeline.errors import check_device

    run_plan(plan, cfg, out, scheduler, check_device(train_device, "--train-device"))
    typer.secho(f"report: {plan.report / 'report.md'}", fg=typer.colors.GREEN)
