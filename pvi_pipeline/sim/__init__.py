"""MuJoCo ALOHA bimanual scenes, the task suite, scripted experts and the closed-loop env.

from pvi_pipeline.sim import make_env, list_tasks, get_task, make_expert, rollout_expert
"""

from pvi_pipeline.sim.env import SimEnv, make_env
from pvi_pipeline.sim.expert import ScriptedExpert, make_expert, replay, rollout_expert
from pvi_pipeline.sim.tasks import get_task, list_tasks

__all__ = [
    "ScriptedExpert",
    "SimEnv",
    "get_task",
    "list_tasks",
    "make_env",
    "make_expert",
    "replay",
    "rollout_expert",
]
