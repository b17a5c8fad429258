"""The measured chance floor of each task: how often policies that do not try "succeed".

    chance_floor("press_button")  # {"successes": 0, "rollouts": 300, "wilson95_upper": 0.0126, "policies": {...}}
    format_floor(chance_floor("press_button"))  # "0/300 (<=1.3 %)"

bench/bench_floors.py measures it (zero, random and jitter sanity policies, 100 seeds each, through
the eval's rollout loop) and writes `chance_floor.json` beside this module. A success rate is only
evidence of skill well above its task's floor.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

FLOOR_FILE = Path(__file__).resolve().with_name("chance_floor.json")
# The policies pooled into the floor (names in `evaluation.policies.SANITY_POLICIES`).
FLOOR_POLICIES = ("zero", "random", "jitter")


@cache
def chance_floors() -> dict[str, dict]:
    """Every measured task's floor entry, {} if never measured."""
    return json.loads(FLOOR_FILE.read_text()) if FLOOR_FILE.is_file() else {}


def chance_floor(task: str) -> dict | None:
    """Pooled floor of one task: successes, rollouts, wilson95_upper (fraction) and per-policy
    counts; None for a task the bench has not measured."""
    return chance_floors().get(task)


def format_floor(entry: dict | None) -> str:
    """ "1/300 (<=1.9 %)": pooled sanity-policy successes and the Wilson 95 % upper bound."""
    if entry is None:
        return "n/a"
    return f"{entry['successes']}/{entry['rollouts']} (<={100 * entry['wilson95_upper']:.1f} %)"
