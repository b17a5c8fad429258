"""The Episode: one demonstration, fully decoded, as every later stage sees it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    """One episode with every view's frames decoded once.

    frames:    view name -> uint8 [T_ep, H, W, 3]
    state:     float32 [T_ep, S]
    action:    float32 [T_ep, A]  (absolute joint targets commanded at each frame)
    timestamp: float32 [T_ep] seconds from the episode start (exact multiples of 1/fps)
    env_state: float32 [T_ep, E] `observation.environment_state` (object poses), or None when
               the dataset has no such feature
    """

    index: int
    task: str
    fps: float
    frames: dict[str, np.ndarray]
    state: np.ndarray
    action: np.ndarray
    timestamp: np.ndarray
    task_index: int = 0
    source: str = ""  # dataset folder the episode came from, for error messages
    env_state: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.state.shape[0])

    @property
    def views(self) -> list[str]:
        return list(self.frames)
