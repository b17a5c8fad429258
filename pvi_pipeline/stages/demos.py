"""`pvi-pipeline demos`: scripted expert demonstrations in MuJoCo, written as one LeRobot v3.0 dataset.

    pvi-pipeline demos --task transfer_cube --episodes 50 --out data/demos --seed 0
    pvi-pipeline demos --task all --episodes 20 --out data/suite --image-size 240x320 --preview

Per task, candidate seeds `seed * 100000 + k` (k = 0, 1, ...) are screened with rendering off
(`--seed` 0..10736 and k < 100000, so every demo seed is below 2**30, where eval's rollout seeds
start, and two base seeds never share a candidate);
the expert's actions of each successful one are replayed with rendering on (the sim replays
bit-exactly) and recorded. Failed seeds are skipped. Several tasks go into **one multi-task
dataset** (LeRobot stores `task_index` per frame and the instruction text in `meta/tasks.parquet`),
task after task, in the order given.

Each frame also records `observation.environment_state` (the task's object poses, named by
`Task.environment_state_names`; robomimic's low-dim observations), when the dataset's tasks share
one layout of it: a single-task dataset always, a mix of tasks with different objects never (one
LeRobot feature has one shape), and a task without objects writes none.

Written under OUT: the dataset itself (`meta/`, `data/`, `videos/`), `meta/pvi_seeds.json`
(episode -> sim task, seed, so eval can avoid training seeds), `demos_config.json` (the resolved
config), and with `--preview` `preview/` (PNG of every camera's first and middle frame and a
side-by-side mp4 per task). Re-running the same command continues where it stopped: committed
episodes are kept, the next seed after the last committed one is tried, nothing is duplicated;
metadata left incomplete by a kill (even one inside the writer's finalize) is rebuilt. A refused
run (other settings, another writer holding the folder) writes nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer
from pydantic import BaseModel, ConfigDict, Field

from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE
from pvi_pipeline.paths import check_out_folder

SEED_STRIDE = 100_000  # candidate seeds of run `seed` are seed * SEED_STRIDE + k, k < SEED_STRIDE
# The largest --seed whose candidate seeds all stay below eval's rollout seeds (and int32).
MAX_SEED = EVAL_SEED_BASE // SEED_STRIDE - 1
CONFIG_FILE = "demos_config.json"


class DemosConfig(BaseModel):
    """Resolved `demos` configuration (saved as OUT/demos_config.json)."""

    model_config = ConfigDict(extra="forbid")

    tasks: list[str] = Field(description="sim task names, in dataset order")
    episodes: int = Field(ge=1, description="successful episodes per task")
    out: str = Field(description="dataset folder")
    seed: int = Field(ge=0, description="base seed (0..MAX_SEED); candidate seeds are seed*100000 + k")
    image_size: tuple[int, int] = Field((240, 320), description="camera image (H, W)")
    preview: bool = False
    max_attempts: int = Field(
        0, ge=0, description="candidate seeds per task before giving up (0: 4 x episodes + 20)"
    )

    def attempts(self) -> int:
        return self.max_attempts or 4 * self.episodes + 20


def parse_image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise UserError(f"--image-size must look like HxW (e.g. 240x320), got {text!r}") from err
    if h <= 0 or w <= 0 or h % 2 or w % 2:
        raise UserError(f"--image-size {text}: height and width must be positive and even (yuv420p video)")
    return h, w


def resolve_tasks(values: list[str]) -> list[str]:
    """`--task` values as every stage reads them: repeated and/or comma separated, or 'all'."""
    from pvi_pipeline.sim import list_tasks

    known = list_tasks()
    names = [t.strip() for v in values for t in v.split(",") if t.strip()]
    tasks = known if "all" in names else list(dict.fromkeys(names))
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise UserError(f"--task: unknown task(s) {unknown}; known: {', '.join(known)} (or 'all')")
    return tasks


def _check_seeds(cfg: DemosConfig) -> None:
    """Candidate seeds seed*SEED_STRIDE + k must stay below EVAL_SEED_BASE and k below the stride
    (the seeds of existing datasets are unchanged: this only refuses what used to overflow)."""
    if not 0 <= cfg.seed <= MAX_SEED:
        raise UserError(
            f"--seed {cfg.seed} is out of range [0, {MAX_SEED}]: demo seeds are seed*{SEED_STRIDE} + k "
            f"and must stay below {EVAL_SEED_BASE}, where eval's rollout seeds start"
        )
    if cfg.attempts() > SEED_STRIDE:
        raise UserError(
            f"{cfg.attempts()} candidate seeds per task (--max-attempts, or 4 x --episodes + 20) is "
            f"more than {SEED_STRIDE}: the candidate seeds of one --seed are seed*{SEED_STRIDE} + k, "
            f"k < {SEED_STRIDE}; lower --max-attempts or --episodes"
        )


def _check_resume(cfg: DemosConfig) -> None:
    """Refuse to continue a folder made with other tasks, seed or image size."""
    path = Path(cfg.out) / CONFIG_FILE
    if not path.is_file():
        return
    saved = DemosConfig.model_validate(json.loads(path.read_text()))
    for name in ("seed", "image_size"):
        if getattr(saved, name) != getattr(cfg, name):
            raise UserError(
                f"{path}: existing dataset was made with {name}={getattr(saved, name)}, not "
                f"{getattr(cfg, name)}; use the same value to continue it, or another --out"
            )
    if cfg.tasks[: len(saved.tasks)] != saved.tasks and saved.tasks[: len(cfg.tasks)] != cfg.tasks:
        raise UserError(
            f"{path}: existing dataset has tasks {saved.tasks}, not {cfg.tasks}; use another --out"
        )


def _finished(cfg: DemosConfig) -> bool:
    """Every task has its episodes committed and the metadata is the finalize of all of them
    (else the writer's reopen and close rebuild it, e.g. after a kill inside finalize)."""
    from pvi_pipeline.data.lerobot_writer import committed_records, metadata_is_current

    records = committed_records(cfg.out)
    if not records or any(
        sum(r["extra"].get("sim_task") == t for r in records) < cfg.episodes for t in cfg.tasks
    ):
        return False
    return metadata_is_current(cfg.out)


def env_state_names(cfg: DemosConfig) -> list[str]:
    """The dataset's `observation.environment_state` names: the tasks' own when they all share
    them, else [] (no feature). A dataset recorded before the feature existed is continued
    without it; one recorded with other names is refused (its episodes could not be mixed)."""
    from pvi_pipeline.data.lerobot_format import COMMITS_DIR, WRITER_FILE
    from pvi_pipeline.sim.tasks import make_task

    layouts = {tuple(make_task(t).environment_state_names()) for t in cfg.tasks}
    names = list(layouts.pop()) if len(layouts) == 1 else []
    out = Path(cfg.out)
    schema = out / WRITER_FILE
    if not schema.is_file() or not any((out / COMMITS_DIR).glob("episode_*.json")):
        return names
    saved = json.loads(schema.read_text()).get("env_state_names") or []
    if saved and saved != names:
        raise UserError(
            f"{schema}: existing dataset records observation.environment_state {saved}; "
            f"tasks {cfg.tasks} give {names or 'none (their objects differ)'}; use another --out"
        )
    return saved


def _record(env, seed: int, actions) -> tuple[dict, object, object, object, bool]:
    """Replay `actions` from reset(seed) with rendering; frames/state/environment_state are those
    seen before each action."""
    import numpy as np

    from pvi_pipeline.sim import replay

    frames: dict[str, list] = {}
    states, env_states = [], []

    def keep(obs, action):
        for view, img in obs["images"].items():
            frames.setdefault(view, []).append(img)
        states.append(obs["state"])
        env_states.append(obs["environment_state"])

    ok = replay(env, seed, actions, on_step=keep)
    stacked = {v: np.stack(f) for v, f in frames.items()}
    state, env_state = (np.stack(x).astype(np.float32) for x in (states, env_states))
    return stacked, state, env_state, np.asarray(actions, np.float32), ok


def run(cfg: DemosConfig) -> Path:
    """Record the demos described by `cfg`; returns the dataset folder. Idempotent on re-run."""
    from tqdm import tqdm

    from pvi_pipeline.atomic import write_json_atomic
    from pvi_pipeline.data.lerobot import LeRobotWriter
    from pvi_pipeline.schemas.keys import VIEWS
    from pvi_pipeline.sim import SimEnv, get_task, make_env, make_expert, rollout_expert

    out = Path(cfg.out)
    _check_seeds(cfg)
    _check_resume(cfg)
    if _finished(cfg):  # needs no writer lock, so a cooperating worker may pass while one holds it
        from pvi_pipeline.data.lerobot_writer import remove_stale_lock

        remove_stale_lock(out)  # a writer killed after its last metadata write left its lock file
        if cfg.preview:
            write_preview(out)
        return out
    env_names = env_state_names(cfg)
    check_out_folder(out, "the dataset", create=True)

    with LeRobotWriter(
        out,
        fps=int(SimEnv.fps),
        views=list(VIEWS),
        image_size=tuple(cfg.image_size),
        env_state_names=env_names,
    ) as writer:
        # Only once the writer accepted the folder: a refused run leaves it as it was. Before the
        # first episode, so every committed episode has its config beside it.
        write_json_atomic(out / CONFIG_FILE, cfg.model_dump())
        done = {t: [r for r in writer.records if r["extra"].get("sim_task") == t] for t in cfg.tasks}
        bar = tqdm(
            total=cfg.episodes * len(cfg.tasks),
            initial=sum(min(len(v), cfg.episodes) for v in done.values()),
            unit="ep",
            desc="demos",
            dynamic_ncols=True,
        )
        for task in cfg.tasks:
            records = done[task]
            if len(records) >= cfg.episodes:
                continue
            spec = get_task(task)
            base = cfg.seed * SEED_STRIDE
            k = (max(r["seed"] for r in records) - base + 1) if records else 0
            screen_env = make_env(task, image_size=tuple(cfg.image_size), render=False)
            expert = make_expert(task, screen_env)
            render_env = make_env(task, image_size=tuple(cfg.image_size), render=True)
            kept, failed = len(records), 0
            try:
                while kept < cfg.episodes:
                    if k >= cfg.attempts():
                        raise UserError(
                            f"task {task}: only {kept}/{cfg.episodes} successful expert episodes in "
                            f"{cfg.attempts()} seeds; the expert may be broken for this task (or raise --max-attempts)"
                        )
                    seed = base + k
                    k += 1
                    actions, ok = rollout_expert(task, seed, env=screen_env, expert=expert)
                    if not ok:
                        failed += 1
                        bar.set_postfix(task=task, failed=failed)
                        continue
                    frames, state, env_state, action, replay_ok = _record(render_env, seed, actions)
                    if not replay_ok:  # replay is meant to be bit-exact; never store a failed demo
                        failed += 1
                        continue
                    writer.add_episode(
                        frames,
                        state,
                        action,
                        task=spec.instruction,
                        seed=seed,
                        extra={"sim_task": task},
                        env_state=env_state if env_names else None,
                    )
                    kept += 1
                    bar.update(1)
                    bar.set_postfix(task=task, failed=failed)
            finally:
                screen_env.close()
                render_env.close()
        bar.close()
    if cfg.preview:
        write_preview(out)
    return out


def _seed_rows(root: Path) -> list[dict]:
    from pvi_pipeline.data.lerobot_format import SEEDS_FILE

    path = root / SEEDS_FILE
    return json.loads(path.read_text())["episodes"] if path.is_file() else []


def write_preview(root: Path) -> Path:
    """PNGs of each camera's first and middle frame and a side-by-side mp4, for the first episode
    of each task, into root/preview/ (decoded from the dataset, so they show what training sees)."""
    import numpy as np
    from PIL import Image

    from pvi_pipeline.data.lerobot import load_episode, open_dataset
    from pvi_pipeline.data.video import write_video

    info = open_dataset(root)
    preview = root / "preview"
    preview.mkdir(exist_ok=True)
    sim_tasks = {r["episode_index"]: r.get("sim_task", "") for r in _seed_rows(root)}
    first: dict[str, int] = {}
    for ep in info.episodes:
        first.setdefault(sim_tasks.get(ep) or info.locations[ep].tasks[0], ep)
    for task, ep_index in first.items():
        ep = load_episode(info, ep_index)
        name = f"{task.replace(' ', '_')}_episode_{ep_index:06d}"
        for view, frames in ep.frames.items():
            Image.fromarray(frames[0]).save(preview / f"{name}_{view}_first.png")
            Image.fromarray(frames[len(frames) // 2]).save(preview / f"{name}_{view}_middle.png")
        side_by_side = np.concatenate([ep.frames[v] for v in ep.views], axis=2)  # [T, H, V*W, 3]
        write_video(preview / f"{name}.mp4", side_by_side, ep.fps)
    return preview


def command(
    task: list[str] = typer.Option(
        ..., "--task", help="Sim task name; repeat or comma-separate for several, or 'all'."
    ),
    episodes: int = typer.Option(50, "--episodes", min=1, help="Successful episodes to record per task."),
    out: Path = typer.Option(..., "--out", help="Output LeRobot v3.0 dataset folder (re-run to continue)."),
    seed: int = typer.Option(
        0, "--seed", min=0, help=f"Base seed, 0..{MAX_SEED}; episode seeds are seed*{SEED_STRIDE} + k."
    ),
    image_size: str = typer.Option("240x320", "--image-size", help="Camera image size HxW (even numbers)."),
    preview: bool = typer.Option(
        False, "--preview", help="Also write PNGs and a side-by-side mp4 to OUT/preview/."
    ),
    max_attempts: int = typer.Option(
        0, "--max-attempts", min=0, help="Seeds tried per task before giving up (0: 4*episodes+20)."
    ),
) -> None:
    """Record scripted expert demos in MuJoCo as one (multi-task) LeRobot v3.0 dataset."""
    cfg = DemosConfig(
        tasks=resolve_tasks(task),
        episodes=episodes,
        out=str(out),
        seed=seed,
        image_size=parse_image_size(image_size),
        preview=preview,
        max_attempts=max_attempts,
    )
    root = run(cfg)
    from pvi_pipeline.data.lerobot import open_dataset

    info = open_dataset(root)
    typer.echo(
        f"{root}: {len(info.episodes)} episodes, {info.num_frames} frames, tasks {list(info.tasks.values())}"
    )
