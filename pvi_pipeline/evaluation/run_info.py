"""What an eval needs to know about a run before loading weights: method, training tasks,
image size and the seeds of its training demos (read from `config.json` and its caches)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from pvi_pipeline.errors import UserError
from pvi_pipeline.evaluation.seeds import demo_seeds_of_dataset
from pvi_pipeline.schemas.keys import VIEWS, image_key


@dataclass
class RunInfo:
    method: str
    training_tasks: list[str]  # task strings of the run's own datasets (instructions or names)
    image_size: tuple[int, int] | None  # (H, W) of the training frames, None if unknown
    demo_seeds: set[int] = field(default_factory=set)
    datasets: list[str] = field(default_factory=list)


def read_run_record(run_dir: str | Path) -> dict:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise UserError(
            f"{path}: not a run directory (no config.json); pass a `pvi-pipeline train --out` folder"
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: unreadable run config ({err})") from err


def _dataset_image_size(root: Path) -> tuple[int, int] | None:
    info = root / "meta" / "info.json"
    if not info.is_file():
        return None
    features = json.loads(info.read_text()).get("features", {})
    for view in VIEWS:
        shape = features.get(image_key(view), {}).get("shape")
        if shape and len(shape) == 3:
            names = features[image_key(view)].get("names") or []
            # LeRobot stores [H, W, C] with names ["height", "width", "channels"].
            if names and names[0] == "channels":
                return int(shape[1]), int(shape[2])
            return int(shape[0]), int(shape[1])
    return None


def describe_run(run_dir: str | Path) -> RunInfo:
    """Run metadata from `config.json` and the root attributes of its caches (no weights)."""
    from pvi_pipeline.cache import CacheStore

    record = read_run_record(run_dir)
    method = record.get("train", {}).get("method", "unknown")
    tasks: list[str] = []
    seeds: set[int] = set()
    roots: list[str] = []
    image_size = None
    for ref in record.get("caches", []):
        store = CacheStore.open(ref["path"])
        for ds in store.layout.datasets:
            tasks.extend(ds.tasks.values())
            root = Path(ds.root)
            roots.append(str(root))
            if root.is_dir():
                seeds |= demo_seeds_of_dataset(root)
                image_size = image_size or _dataset_image_size(root)
    return RunInfo(
        method=method,
        training_tasks=list(dict.fromkeys(tasks)),
        image_size=image_size,
        demo_seeds=seeds,
        datasets=roots,
    )


def sim_task_names(training_tasks: list[str]) -> list[str]:
    """The sim tasks a run trained on, in its order: each recorded task string is a registry name
    or a task's instruction (as `runner._is_training_task` reads them); others are left out."""
    from pvi_pipeline.sim import get_task, list_tasks

    by_text = {}
    for name in list_tasks():
        by_text[name] = by_text[get_task(name).instruction] = name
    return list(dict.fromkeys(by_text[t] for t in training_tasks if t in by_text))
