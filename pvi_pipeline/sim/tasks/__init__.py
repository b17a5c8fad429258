"""The task suite: one module per task, found by name and imported lazily.

Adding a task = one new file defining a `Task` subclass named `TASK` + one line in `_REGISTRY`.
"""

from __future__ import annotations

import importlib

from pvi_pipeline.errors import UserError
from pvi_pipeline.sim.tasks.base import Task, TaskSpec

# name -> module under pvi_pipeline.sim.tasks (module name == task name).
_REGISTRY: tuple[str, ...] = (
    "transfer_cube",
    "insertion",
    "press_button",
    "press_then_pick",
    "stack_cubes",
    "lift_bar",
    "cued_pick",
)


def list_tasks() -> list[str]:
    return list(_REGISTRY)


def task_class(name: str) -> type[Task]:
    if name not in _REGISTRY:
        raise UserError(f"unknown sim task {name!r}; known tasks: {', '.join(_REGISTRY)}")
    return importlib.import_module(f"pvi_pipeline.sim.tasks.{name}").TASK


def get_task(name: str) -> TaskSpec:
    """The task's spec: .name .family .instruction .max_steps."""
    return task_class(name).spec


def make_task(name: str) -> Task:
    """A fresh task instance (it holds per-episode latches, so one per env)."""
    return task_class(name)()


__all__ = ["Task", "TaskSpec", "get_task", "list_tasks", "make_task", "task_class"]
