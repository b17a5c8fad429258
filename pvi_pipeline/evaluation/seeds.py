"""Rollout seeds: a range disjoint from the seeds used for training demos.

Demos use seeds `seed * 100000 + k` (`stages/demos.py`, below 2**30 for demo seeds < 10737,
recorded in `meta/pvi_seeds.json`); every rollout seed lies at
or above `EVAL_SEED_BASE` = 2**30, so an eval never replays a training layout. Rollout `i` of an
eval with `--seed S` gets `EVAL_SEED_BASE + S + i` for every task (same initial conditions
across methods, as the paper's "different rollout seeds" per rollout).
"""

from __future__ import annotations

import json
from pathlib import Path

from pvi_pipeline.errors import UserError

EVAL_SEED_BASE = 2**30
# Seeds are passed to numpy / MuJoCo resets; stay inside int32.
_SEED_LIMIT = 2**31 - 1


def rollout_seeds(seed: int, episodes: int) -> list[int]:
    """Seeds of rollouts 0..episodes-1 for the eval `--seed seed`."""
    if seed < 0 or episodes < 0:
        raise UserError(f"--seed and --episodes must be >= 0, got seed={seed} episodes={episodes}")
    seeds = [EVAL_SEED_BASE + seed + i for i in range(episodes)]
    if seeds and seeds[-1] > _SEED_LIMIT:
        raise UserError(
            f"--seed {seed} with --episodes {episodes} passes the int32 seed limit; use a smaller --seed"
        )
    return seeds


def demo_seeds_of_dataset(root: str | Path) -> set[int]:
    """Seeds recorded by the demos stage for a LeRobot dataset, or an empty set if none are recorded.

    Reads `meta/pvi_seeds.json` (what `pvi-pipeline demos` writes: {"episodes": [{"seed": ...}]}),
    and for datasets from elsewhere `meta/info.json` (`demo_seeds` / `seeds` lists) and a `seed`
    column of the per-episode metadata.
    """
    root = Path(root)
    found: set[int] = set()
    pvi_seeds = root / "meta" / "pvi_seeds.json"
    if pvi_seeds.is_file():
        for row in json.loads(pvi_seeds.read_text()).get("episodes", []):
            if row.get("seed") is not None:
                found.add(int(row["seed"]))
    info = root / "meta" / "info.json"
    if info.is_file():
        meta = json.loads(info.read_text())
        for key in ("demo_seeds", "seeds"):
            if isinstance(meta.get(key), list):
                found.update(int(s) for s in meta[key])
    episodes_dir = root / "meta" / "episodes"
    files = sorted(episodes_dir.rglob("*.parquet")) if episodes_dir.is_dir() else []
    if files:
        import pyarrow.parquet as pq

        for f in files:
            table = pq.read_table(f)
            for col in ("seed", "demo_seed"):
                if col in table.column_names:
                    found.update(int(s) for s in table.column(col).to_pylist() if s is not None)
    jsonl = root / "meta" / "episodes.jsonl"  # v2.1 datasets
    if jsonl.is_file():
        for line in jsonl.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                for col in ("seed", "demo_seed"):
                    if row.get(col) is not None:
                        found.add(int(row[col]))
    return found


def check_disjoint(eval_seeds: list[int], demo_seeds: set[int], source: str = "training demos") -> None:
    """Raise `UserError` if a rollout seed was used to record a training demo."""
    overlap = sorted(set(eval_seeds) & demo_seeds)
    if overlap:
        raise UserError(
            f"rollout seeds {overlap[:5]} were used for {source}; choose another --seed "
            f"(rollout seeds start at {EVAL_SEED_BASE} + --seed)"
        )
