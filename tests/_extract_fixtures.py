"""Small LeRobot datasets written with the data layer's writer, for the extract tests."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from pvi_pipeline.data.lerobot import DatasetSchema, LeRobotWriter
from pvi_pipeline.data.synthetic import random_episode
from pvi_pipeline.schemas.keys import VIEWS


def make_dataset(
    root: Path, episodes: int = 3, length: int = 8, seed: int = 0, task: str = "task a", packed: bool = True
) -> Path:
    schema = DatasetSchema(fps=50, views=list(VIEWS), image_size=(32, 48), packed=packed)
    with LeRobotWriter(root, schema) as w:
        for e in range(episodes):
            frames, state, action = random_episode(length + e, VIEWS, (32, 48), seed=seed * 100 + e)
            w.add_episode(frames, state, action, task=task, seed=e)
    return root


def array_digests(store_path: Path) -> dict[str, str]:
    """sha256 of every file under the store's feature arrays (chunks and zarr.json), by path."""
    out = {}
    for dirpath, _dirs, files in os.walk(store_path):
        rel = Path(dirpath).relative_to(store_path)
        if rel.parts and rel.parts[0] == "_ledger":
            continue
        for f in files:
            if f.endswith((".parquet", ".tmp")) or f == "extract.json":
                continue
            out[str(rel / f)] = hashlib.sha256((Path(dirpath) / f).read_bytes()).hexdigest()
    return out
