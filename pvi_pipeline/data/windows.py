"""Frame windows and action chunks for one anchor frame.

The same functions serve extraction (whole episodes) and online evaluation (a growing history):
`window_frame_indices` only looks at `timestamps[: t + 1]`, so passing the full episode or the
history seen so far gives the same indices.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

# Ties (a target time exactly halfway between two frames, e.g. 0.25 s back at 50 fps = 12.5
# frames) go to the later frame. Distances are compared with this slack so float32 timestamps
# and float64 arithmetic cannot flip a tie differently at extract and eval time.
_TIE_S = 1e-6


class WindowSpec(BaseModel):
    """Which frames and actions one sample uses.

    num_frames frames sampled at sample_fps ending at the anchor frame (the paper: 8 frames at
    4 fps for V-JEPA2, the last of them for DINOv2), and action_horizon future actions.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    num_frames: int = Field(8, ge=1, description="history frames per sample, the anchor frame last")
    sample_fps: float = Field(4.0, gt=0, description="rate at which history frames are sampled (Hz)")
    action_horizon: int = Field(16, ge=1, description="future actions per sample (GR00T N1.5: 16)")

    def to_dict(self) -> dict:
        return self.model_dump()

    @classmethod
    def from_dict(cls, d: dict) -> WindowSpec:
        return cls.model_validate(d)


def window_frame_indices(timestamps: np.ndarray, t: int, spec: WindowSpec) -> np.ndarray:
    """Indices int64 [num_frames] of the frames at times ts[t] - k / sample_fps, k = T-1 .. 0.

    timestamps: [T_seen] seconds, increasing; only timestamps[: t + 1] are used, so a history
    prefix works as well as the whole episode. Each target time maps to the nearest frame
    (ties to the later frame); targets before the first frame repeat frame 0. The last index is
    always t.
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    if not 0 <= t < len(ts):
        raise IndexError(f"anchor frame {t} outside the {len(ts)} timestamps given")
    seen = ts[: t + 1]
    k = np.arange(spec.num_frames - 1, -1, -1, dtype=np.float64)
    targets = seen[t] - k / spec.sample_fps  # [num_frames]
    hi = np.clip(np.searchsorted(seen, targets, side="left"), 0, t)  # first frame at or after target
    lo = np.clip(hi - 1, 0, t)
    take_lo = (targets - seen[lo]) < (seen[hi] - targets) - _TIE_S
    return np.where(take_lo, lo, hi).astype(np.int64)


def action_chunk(action: np.ndarray, t: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Actions a[t : t + horizon] as float32 [horizon, A] and a bool mask [horizon].

    Past the episode end the chunk repeats the last action and the mask is False there.
    """
    action = np.asarray(action, dtype=np.float32)
    n = len(action)
    if not 0 <= t < n:
        raise IndexError(f"anchor frame {t} outside an episode of {n} actions")
    idx = np.arange(t, t + horizon)
    mask = idx < n
    return action[np.minimum(idx, n - 1)], mask
