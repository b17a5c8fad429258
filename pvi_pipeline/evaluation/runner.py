"""Run an eval: plan rollouts, skip finished ones, execute locally or on Dask, write results.

    result = run_eval(EvalConfig(out="evals/pvi", run="runs/pvi", tasks=["transfer_cube"], episodes=10))

Work unit = one rollout (task, episode_ix, seed). A worker commits each finished rollout as its
own part file (see `rollouts.py`), so a killed eval resumes by re-running the same command.
Results do not depend on which worker ran which rollout: the env and the policy's sampler are
both seeded by the rollout seed.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from pvi_pipeline.atomic import replacing
from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation import rollouts as rollouts_io
from pvi_pipeline.evaluation.config import EvalConfig, save_or_check_config
from pvi_pipeline.evaluation.eval_info import build_eval_info, write_eval_info
from pvi_pipeline.evaluation.seeds import check_disjoint, rollout_seeds
from pvi_pipeline.leases import OwnerLock

DEFAULT_IMAGE_SIZE = (240, 320)


@dataclass(frozen=True)
class RolloutUnit:
    task: str
    episode_ix: int
    seed: int
    record_video: bool


@dataclass
class EvalResult:
    out: Path
    table: object  # pyarrow.Table, rows as rollouts.SCHEMA
    eval_info: dict
    ran: int  # rollouts executed in this call (the rest were already finished)


# --- what the eval is about -------------------------------------------------------------------


def resolve(cfg: EvalConfig) -> dict:
    """Facts saved beside the config: label, method, training tasks, image size, demo seeds checked.

    Loads nothing heavy for sanity policies; for a run, reads its metadata only.
    """
    from pvi_pipeline.sim import get_task

    specs = {t: get_task(t) for t in cfg.tasks}  # UserError for an unknown task
    facts: dict = {"label": cfg.policy_name, "method": cfg.policy, "training_tasks": None}
    image_size = cfg.image_size
    demo_seeds: set[int] = set()
    if cfg.policy == "run":
        from pvi_pipeline.evaluation.run_info import describe_run

        if cfg.server:
            from pvi_pipeline.serve.client import run_info

            meta = _served_metadata(cfg)
            info, checkpoint = run_info(meta), meta.get("checkpoint")
            run_dir = _local_served_run(cfg, meta)
        else:
            from pvi_pipeline.training.checkpoint import require_checkpoint

            info, checkpoint = describe_run(cfg.run), require_checkpoint(Path(cfg.run)).identity()
            run_dir = str(Path(cfg.run).resolve())
        # run: the folder the report reads (parameters, loss); None for a served run known by name only
        facts.update(method=info.method, training_tasks=info.training_tasks, run=run_dir)
        facts["checkpoint"] = checkpoint  # the weights every rollout of this folder comes from
        image_size = image_size or info.image_size
        demo_seeds = info.demo_seeds
    facts["image_size"] = list(image_size or DEFAULT_IMAGE_SIZE)
    facts["task_groups"] = {t: s.family for t, s in specs.items()}
    facts["in_training_tasks"] = {t: _is_training_task(specs[t], facts["training_tasks"]) for t in cfg.tasks}
    check_disjoint(rollout_seeds(cfg.seed, cfg.episodes), demo_seeds)
    facts["demo_seeds_checked"] = len(demo_seeds)
    return facts


def _served_metadata(cfg: EvalConfig) -> dict:
    """The metadata a policy server reports, after checking that it serves `cfg.run` (a run's name,
    or a local run folder of that name) at the frame size the eval renders."""
    from pvi_pipeline.serve.client import fetch_metadata

    meta = fetch_metadata(cfg.server)
    if Path(cfg.run).name != meta["run"]:
        raise UserError(
            f"--server {cfg.server} serves run {meta['run']}, not --run {cfg.run}; "
            f"leave out --run to evaluate the served run"
        )
    served_size = meta.get("image_size")
    if cfg.image_size and served_size and list(cfg.image_size) != list(served_size):
        raise UserError(
            f"--image-size {cfg.image_size[0]}x{cfg.image_size[1]}: the server at {cfg.server} takes "
            f"{served_size[0]}x{served_size[1]} frames (the run's training size); leave out --image-size"
        )
    return meta


def _local_served_run(cfg: EvalConfig, meta: dict) -> str | None:
    """The local folder of the served run when --run names one (it must hold the served weights,
    so the report's parameters and loss curves are the served model's); None for a name only."""
    from pvi_pipeline.training.checkpoint import require_checkpoint

    local = Path(cfg.run)
    if not (local / "config.json").is_file():
        return None
    here = require_checkpoint(local).identity()
    if here != meta.get("checkpoint"):
        raise UserError(
            f"--run {cfg.run} holds weights {here}, but --server {cfg.server} serves {meta.get('checkpoint')} "
            f"of run {meta['run']}; give the folder of the served weights, or leave out --run"
        )
    return str(local.resolve())


def _is_training_task(spec, training_tasks: list[str] | None) -> bool:
    """A run's training tasks may be recorded as registry names or as instruction strings."""
    if training_tasks is None:  # sanity policies: every task is theirs
        return True
    return spec.name in training_tasks or spec.instruction in training_tasks


def plan_units(cfg: EvalConfig) -> list[RolloutUnit]:
    seeds = rollout_seeds(cfg.seed, cfg.episodes)
    return [
        RolloutUnit(task, i, seed, record_video=i < cfg.videos)
        for task in cfg.tasks
        for i, seed in enumerate(seeds)
    ]


# --- one rollout, in whichever process runs it --------------------------------------------------


class _WorkerState:
    """What a worker process keeps between rollouts: the policy (loaded once) and one env per
    (task, render). A per-process cache is the point of a worker, so it lives in `_WORKERS`."""

    def __init__(self, cfg: EvalConfig, facts: dict):
        self.cfg, self.facts = cfg, facts
        self.policy = make_policy(cfg, facts)
        self.envs: dict[tuple[str, bool], object] = {}

    def env(self, task: str, render: bool):
        from pvi_pipeline.sim import make_env

        key = (task, render)
        if key not in self.envs:
            self.envs[key] = make_env(task, image_size=tuple(self.facts["image_size"]), render=render)
        return self.envs[key]


_WORKERS: dict[str, _WorkerState] = {}


def make_policy(cfg: EvalConfig, facts: dict):
    from pvi_pipeline.evaluation.policies import SANITY_POLICIES

    if cfg.server:
        from pvi_pipeline.serve.client import RemotePolicy

        policy = RemotePolicy(
            cfg.server,
            action_steps=cfg.action_steps,
            sample_steps=cfg.sample_steps,
            # Always sent: the server executes chunks as this eval's config says, whatever its defaults.
            temporal_ensemble="off" if cfg.temporal_ensemble is None else cfg.temporal_ensemble,
        )
        _check_weights(cfg, facts, policy.metadata.get("checkpoint"))
        return policy
    if cfg.policy == "run":
        from pvi_pipeline.evaluation.runtime import RunPolicy

        step = (facts.get("checkpoint") or {}).get("step")  # pinned: the run may train on meanwhile
        policy = RunPolicy.from_run(
            cfg.run,
            action_steps=cfg.action_steps,
            sample_steps=cfg.sample_steps,
            ensemble=cfg.temporal_ensemble,
            device=cfg.device,
            step=step,
        )
        _check_weights(cfg, facts, policy.checkpoint)
        return policy
    return SANITY_POLICIES[cfg.policy]()


def _check_weights(cfg: EvalConfig, facts: dict, loaded: dict | None) -> None:
    """A worker must roll out the weights the eval recorded, not whatever is newest now."""
    if facts.get("checkpoint") and loaded != facts["checkpoint"]:
        raise UserError(
            f"{cfg.out}: the eval records weights {facts['checkpoint']} of run {cfg.run}, but the policy "
            f"loaded {loaded} (the checkpoint was rewritten, or the server restarted on other weights); "
            "run the eval again"
        )


def execute_unit(cfg_json: str, facts_json: str, unit: RolloutUnit) -> rollouts_io.RolloutRecord:
    """Run one rollout, write its video (if recorded) and commit its part file."""
    from pvi_pipeline.data.video import write_video
    from pvi_pipeline.evaluation.rollout import add_caption, mark_outcome, run_rollout
    from pvi_pipeline.sim import get_task

    key = cfg_json + facts_json
    if key not in _WORKERS:
        _WORKERS[key] = _WorkerState(EvalConfig.model_validate_json(cfg_json), json.loads(facts_json))
    state = _WORKERS[key]
    cfg, facts = state.cfg, state.facts
    task = get_task(unit.task)
    env = state.env(unit.task, render=state.policy.needs_images or unit.record_video)
    max_steps = min(cfg.max_steps or task.max_steps, task.max_steps)
    result = run_rollout(env, state.policy, task, unit.seed, max_steps, record=unit.record_video)
    video = ""
    if unit.record_video:
        rel = (
            Path("videos")
            # LeRobot's <task group>_<task> folder; a family such as "press/switch" must not nest.
            / f"{facts['task_groups'][unit.task].replace('/', '-')}_{unit.task}"
            / f"eval_episode_{unit.episode_ix}.mp4"
        )
        with replacing(Path(cfg.out) / rel, suffix=".tmp.mp4") as tmp:  # per-process temp name
            frames = add_caption(result.frames, unit.task, unit.seed, result.success, facts["label"])
            write_video(tmp, mark_outcome(frames, result.success), fps=env.fps)
        video = str(rel)
    record = rollouts_io.RolloutRecord(
        task=unit.task,
        episode_ix=unit.episode_ix,
        seed=unit.seed,
        success=result.success,
        steps=result.steps,
        time_s=result.time_s,
        in_training_tasks=facts["in_training_tasks"][unit.task],
        policy=facts["label"],
        video=video,
        aborted=result.aborted,
        outcome=json.dumps(result.outcome, sort_keys=True) if result.outcome else "",
        abort_reason=result.abort_reason,
    )
    rollouts_io.write_part(cfg.out, record)
    return record


def _init_worker() -> None:
    # Each process gets one core's worth of threads: workers share a small machine.
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)


# --- the whole eval ----------------------------------------------------------------------------


def run_eval(cfg: EvalConfig, on_record=None, overwrite: bool = False) -> EvalResult:
    """Run every unfinished rollout of `cfg`, then write rollouts.parquet and eval_info.json.

    Idempotent: re-running the same config skips finished rollouts (a killed eval resumes).
    One eval writes a folder at a time (a second is refused, naming the holder); `overwrite`
    deletes the folder's earlier rollouts first. on_record(record) is called in this process
    after each rollout finishes (tests, progress).
    """
    if cfg.workers > 1 and cfg.scheduler:
        raise UserError("--workers and --scheduler are exclusive (Dask workers are set on the cluster)")
    out = Path(cfg.out)
    with OwnerLock(out, "eval"):
        if overwrite and out.exists():
            shutil.rmtree(out)
        return _run_eval_owned(cfg, out, on_record)


def _run_eval_owned(cfg: EvalConfig, out: Path, on_record) -> EvalResult:
    facts = resolve(cfg)
    save_or_check_config(cfg, facts)
    units = plan_units(cfg)
    planned = {(u.task, u.episode_ix) for u in units}
    done = rollouts_io.finished_rollouts(out)
    todo = [u for u in units if (u.task, u.episode_ix) not in done]
    prior = [r for r in rollouts_io.read_parts(out) if (r.task, r.episode_ix) in planned]
    start = time.perf_counter()
    cfg_json, facts_json = cfg.model_dump_json(), json.dumps(facts, sort_keys=True)
    if cfg.progress:
        from pvi_pipeline.evaluation.summary import eval_summary

        print(eval_summary(cfg, facts, len(todo), len(prior)), flush=True)
    with _Progress(cfg, total=len(todo) + len(prior), prior=prior) as progress:
        for record in _execute(cfg, cfg_json, facts_json, todo):
            progress.update(record)
            if on_record is not None:
                on_record(record)
    table = rollouts_io.merge_rollouts(out, cfg.tasks, keep=planned)
    info = build_eval_info(table, facts["task_groups"], eval_s=time.perf_counter() - start)
    info["labels"] = {  # added: tasks the run never trained on are labelled "(unseen)"
        t: t if facts["in_training_tasks"][t] else f"{t} (unseen)" for t in cfg.tasks
    }
    write_eval_info(out, info)
    return EvalResult(out=out, table=table, eval_info=info, ran=len(todo))


def _execute(cfg: EvalConfig, cfg_json: str, facts_json: str, todo: list[RolloutUnit]):
    """Yield each finished RolloutRecord, in completion order."""
    if not todo:
        return
    if cfg.scheduler:
        from distributed import Client, as_completed

        with Client(cfg.scheduler) as client:
            client.run(_init_worker)
            futures = [client.submit(execute_unit, cfg_json, facts_json, u, pure=False) for u in todo]
            for future in as_completed(futures):
                yield future.result()
    elif cfg.workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: no forked torch/EGL state; each worker loads the policy once.
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_init_worker) as pool:
            futures = [pool.submit(execute_unit, cfg_json, facts_json, u) for u in todo]
            for future in as_completed(futures):
                yield future.result()
    else:
        for unit in todo:
            yield execute_unit(cfg_json, facts_json, unit)


class _Progress:
    """tqdm bar over all rollouts of the eval with the running success rate as postfix."""

    def __init__(self, cfg: EvalConfig, total: int, prior: list):
        from tqdm import tqdm

        self.n = len(prior)
        self.k = sum(r.success for r in prior)
        self.bar = tqdm(total=total, initial=self.n, desc=f"eval {cfg.policy_name}", disable=not cfg.progress)
        self._postfix()

    def _postfix(self) -> None:
        rate = 100.0 * self.k / self.n if self.n else 0.0
        self.bar.set_postfix_str(f"success {self.k}/{self.n} ({rate:.0f}%)")

    def update(self, record) -> None:
        self.n += 1
        self.k += int(record.success)
        self._postfix()
        self.bar.update(1)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()
