"""One closed-loop rollout, and the frames of its video."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pvi_pipeline.schemas.keys import VIEWS

# Outcome bar colours (RGB) drawn around every frame of a recorded rollout.
_SUCCESS_RGB = (40, 200, 60)
_FAILURE_RGB = (220, 40, 40)
_BORDER = 4


@dataclass
class RolloutResult:
    """success: env.success() when the rollout stopped; steps: env steps taken;
    frames: uint8 [steps + 1, H, V*W, 3] (views side by side) when recorded, else None."""

    success: bool
    steps: int
    time_s: float
    frames: np.ndarray | None = None
    aborted: bool = False  # the policy produced a non-finite action: the rollout failed there
    outcome: dict = field(default_factory=dict)  # the task's `outcome()` when the rollout stopped
    abort_reason: str = ""  # why it was aborted ("" when it was not), e.g. "step 3: non-finite action"


class PolicyDiverged(Exception):
    """The policy has no finite action for this step (a served policy says so instead of sending
    NaN). `run_rollout` ends the rollout as aborted, as it does for a non-finite action."""


def non_finite_reason(action: np.ndarray) -> str | None:
    """The reason "non-finite action (k of n values NaN/inf)", or None for a finite action."""
    bad = int(np.count_nonzero(~np.isfinite(action)))
    return f"non-finite action ({bad} of {action.size} values NaN/inf)" if bad else None


def side_by_side(images: dict[str, np.ndarray]) -> np.ndarray:
    """uint8 [H, V*W, 3]: the views in `keys.VIEWS` order (others after, sorted)."""
    order = [v for v in VIEWS if v in images] + sorted(v for v in images if v not in VIEWS)
    return np.concatenate([images[v] for v in order], axis=1)


def mark_outcome(frames: np.ndarray, success: bool) -> np.ndarray:
    """Frames [T, H, W, 3] with a green (success) or red (failure) border, padded to even H, W."""
    t, h, w, _ = frames.shape
    out = np.zeros((t, h + (h % 2) + 2 * _BORDER, w + (w % 2) + 2 * _BORDER, 3), dtype=np.uint8)
    out[:] = np.asarray(_SUCCESS_RGB if success else _FAILURE_RGB, dtype=np.uint8)
    out[:, _BORDER : _BORDER + h, _BORDER : _BORDER + w] = frames
    return out


CAPTION_HEIGHT = 26  # px: two lines of Pillow's default font under the views


def add_caption(frames: np.ndarray, task: str, seed: int, success: bool, policy: str) -> np.ndarray:
    """Frames [T, H, W, 3] with a caption strip below: the frame's step, task, seed, policy, the
    outcome and what the border colour means (frame i shows the state after step i). The most
    telling words come first, as narrow videos clip the end of a line."""
    from PIL import Image, ImageDraw, ImageFont

    t, h, w, _ = frames.shape
    font = ImageFont.load_default()
    colour = _SUCCESS_RGB if success else _FAILURE_RGB
    outcome = f"{'SUCCESS' if success else 'FAILURE'} - border: green = success, red = failure"
    out = np.concatenate([frames, np.zeros((t, CAPTION_HEIGHT, w, 3), dtype=np.uint8)], axis=1)
    for i in range(t):
        strip = Image.fromarray(out[i, h:])
        draw = ImageDraw.Draw(strip)
        draw.text(
            (3, 1), f"step {i}/{t - 1} | {task} | seed {seed} | {policy}", fill=(235, 235, 235), font=font
        )
        draw.text((3, 13), outcome, fill=colour, font=font)
        out[i, h:] = np.asarray(strip)
    return out


def run_rollout(env, policy, task, seed: int, max_steps: int, record: bool = False) -> RolloutResult:
    """Reset `env` with `seed`, step `policy` until the task succeeds or `max_steps` steps ran.

    Stops at the first step where `env.success()` holds (LeRobot's `terminated`); success is
    the strict end-state check at that point. A non-finite action (a diverged policy), or a
    policy raising `PolicyDiverged`, ends the rollout as a failure with `aborted=True` and the
    reason in `abort_reason`, instead of failing the whole eval (the eval then reports it).
    """
    start = time.perf_counter()
    obs = env.reset(seed)
    policy.reset(env, task, seed)
    frames = [side_by_side(obs["images"])] if record else None
    wants_frame = getattr(policy, "wants_frame", None)  # render only the frames the policy uses
    success = False
    reason = None
    steps = 0
    while steps < max_steps:
        try:
            action = np.asarray(policy.act(obs), dtype=np.float32)
            reason = non_finite_reason(action)
        except PolicyDiverged as err:
            reason = str(err)
        if reason:
            break
        obs = env.step(action, render=record or wants_frame is None or wants_frame(steps + 1))
        steps += 1
        if record:
            frames.append(side_by_side(obs["images"]))
        if env.success():
            success = True
            break
    return RolloutResult(
        success=success,
        steps=steps,
        time_s=time.perf_counter() - start,
        frames=np.stack(frames) if record else None,
        aborted=reason is not None,
        outcome=env.task.outcome(),
        abort_reason=f"step {steps}: {reason}" if reason else "",
    )
