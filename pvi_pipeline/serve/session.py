"""One client's closed loop on the server: a `RunPolicy.session()` plus the checks of each request.

A session holds what `RunPolicy` holds for one rollout (frame history, action queue, sampler
generator seeded by the reset seed) on top of the model the server loaded once. Requests are
checked completely before anything changes, so a malformed one gets an error reply and leaves
the episode exactly where it was. Inputs must be finite and frames of the run's size; an action
that comes out non-finite (a diverged model, or a state far outside training) is never sent: the
reply is an error with code "non_finite_action", and the episode needs a reset.
"""

from __future__ import annotations

import contextlib
import time
from types import SimpleNamespace

import numpy as np

from pvi_pipeline.errors import UserError

OBS_KEYS = ("state", "images", "environment_state", "instruction")
RESET_KEYS = (
    "type",
    "seed",
    "task",
    "instruction",
    "fps",
    "action_steps",
    "sample_steps",
    "temporal_ensemble",
)
# Control rates a reset may ask for (Hz): the runtime stamps step t at t / fps.
FPS_RANGE = (1.0, 1000.0)


class RequestError(UserError):
    """A request the server refuses (its reply is {"type": "error", "code", "message"})."""

    code = "bad_request"


class NonFiniteAction(RequestError):
    """The policy's action for this step is NaN or infinite; it is not sent."""

    code = "non_finite_action"


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array of shape {list(value.shape)}"
    return f"a {type(value).__name__}"


def _vector(obs: dict, key: str, dim: int) -> np.ndarray:
    value = obs.get(key)
    if not (isinstance(value, np.ndarray) and value.dtype == np.float32 and value.shape == (dim,)):
        raise RequestError(f"obs.{key}: expected a float32 array of shape [{dim}], got {_describe(value)}")
    bad = np.flatnonzero(~np.isfinite(value))
    if bad.size:
        raise RequestError(
            f"obs.{key}: non-finite values (NaN/inf) at indices {bad[:8].tolist()}; send finite float32 values"
        )
    return value


def _fps(msg: dict, default: float) -> float:
    fps = msg.get("fps", default)
    lo, hi = FPS_RANGE
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not lo <= fps <= hi:
        raise RequestError(
            f"reset.fps: expected the control rate in Hz, a number in [{lo:g}, {hi:g}], got {fps!r}"
        )
    return float(fps)


def _ensemble(msg: dict, default: float | None) -> float | None:
    """reset.temporal_ensemble: a weight decay m >= 0 (ACT: 0.01), or "off"; absent: the server's."""
    if "temporal_ensemble" not in msg:
        return default
    value = msg["temporal_ensemble"]
    if value == "off":
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < float("inf"):
        raise RequestError(
            f'reset.temporal_ensemble: expected a weight decay m >= 0 (ACT: 0.01) or "off", got {value!r}'
        )
    return float(value)


def _int_field(msg: dict, key: str, low: int, required: bool = False) -> int | None:
    value = msg.get(key)
    if value is None and not required:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise RequestError(f"reset.{key}: expected an integer >= {low}, got {value!r}")
    return int(value)


class Session:
    """reset(msg) / act(msg) of one connection; `metadata` is what the server sent on connect."""

    def __init__(self, policy, metadata: dict, model_lock):
        self.base, self.metadata, self.model_lock = policy, metadata, model_lock
        self.policy = None  # a RunPolicy session, made by each reset
        self.instruction = ""
        self.frame_shape: tuple[int, ...] | None = None  # [H, W, 3] of this episode's frames
        self.broken: str | None = None  # an internal error mid-step: the episode needs a reset

    # --- reset -------------------------------------------------------------------------------

    def reset(self, msg: dict) -> dict:
        """Start an episode: {"seed", "instruction" or "task", "fps"?, "action_steps"?, "sample_steps"?}."""
        unknown = sorted(set(msg) - set(RESET_KEYS))
        if unknown:
            raise RequestError(f"reset: unknown key(s) {unknown}; expected {', '.join(RESET_KEYS[1:])}")
        seed = _int_field(msg, "seed", 0, required=True)
        action_steps = _int_field(msg, "action_steps", 1)
        sample_steps = _int_field(msg, "sample_steps", 1)
        fps = _fps(msg, self.metadata["fps"])
        ensemble = _ensemble(msg, self.base.ensemble)
        instruction = msg.get("instruction")
        if instruction is None and msg.get("task") is not None:
            from pvi_pipeline.sim import get_task

            if not isinstance(msg["task"], str):
                raise RequestError(f"reset.task: expected a sim task name, got {msg['task']!r}")
            instruction = get_task(msg["task"]).instruction  # UserError naming the known tasks
        if not isinstance(instruction, str) or not instruction:
            raise RequestError("reset: give instruction (the task text) or task (a sim task name)")
        horizon = self.metadata["action_horizon"]
        if action_steps is not None and action_steps > horizon:
            raise RequestError(
                f"reset.action_steps {action_steps}: must be between 1 and the horizon {horizon}"
            )
        policy = self.base.session(action_steps=action_steps, sample_steps=sample_steps, ensemble=ensemble)
        # The runtime reads only env.fps (its timestamps) and seeds its sampler with the seed.
        policy.reset(SimpleNamespace(fps=float(fps)), None, seed)
        self.policy, self.instruction, self.frame_shape, self.broken = policy, instruction, None, None
        return {
            "type": "reset",
            "action_steps": policy.action_steps,
            "sample_steps": policy.sample_steps,
            "temporal_ensemble": "off" if policy.ensemble is None else policy.ensemble,
            "wants_frame": policy.wants_frame(0),
        }

    # --- act ---------------------------------------------------------------------------------

    def check_obs(self, obs) -> dict:
        """The observation of the next step as `RunPolicy.act` reads it; RequestError naming the
        field otherwise (keys, dtypes, shapes, camera names and count, a frame the windows need)."""
        if not isinstance(obs, dict):
            raise RequestError(f"act.obs: expected a map of {', '.join(OBS_KEYS)}, got {_describe(obs)}")
        meta = self.metadata
        allowed = {"state", "images", "instruction"} | (
            {"environment_state"} if meta["env_state_dim"] else set()
        )
        unknown = sorted(set(obs) - allowed)
        if unknown:
            hint = (
                " (this run was trained without environment_state)" if "environment_state" in unknown else ""
            )
            raise RequestError(f"obs: unknown key(s) {unknown}{hint}; expected {', '.join(sorted(allowed))}")
        out = {"state": _vector(obs, "state", meta["state_dim"]), "instruction": self.instruction}
        if meta["env_state_dim"]:
            out["environment_state"] = _vector(obs, "environment_state", meta["env_state_dim"])
        if "instruction" in obs:
            if not isinstance(obs["instruction"], str) or not obs["instruction"]:
                raise RequestError(
                    f"obs.instruction: expected a non-empty string, got {obs['instruction']!r}"
                )
            out["instruction"] = obs["instruction"]
        out["images"] = self._check_images(obs.get("images"))
        t = len(self.policy.history.timestamps)
        if not out["images"] and self.policy.wants_frame(t):
            raise RequestError(
                f"obs.images: step {t} needs its frame (the last reply said wants_frame: true); "
                f"send one uint8 [H, W, 3] image per camera {meta['views']}"
            )
        return out

    def _check_images(self, images) -> dict:
        if images is None or (isinstance(images, dict) and not images):
            return {}
        views, size = self.metadata["views"], self.metadata.get("image_size")
        if not isinstance(images, dict):
            raise RequestError(f"obs.images: expected a map of camera name -> image, got {_describe(images)}")
        if set(images) != set(views):
            raise RequestError(
                f"obs.images: expected the run's {len(views)} cameras {views}, "
                f"got {len(images)}: {sorted(map(str, images))}"
            )
        for view in views:
            img = images[view]
            if not (
                isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
            ):
                raise RequestError(
                    f"obs.images.{view}: expected a uint8 array [H, W, 3], got {_describe(img)}"
                )
            if size and list(img.shape[:2]) != list(size):
                raise RequestError(
                    f"obs.images.{view}: a {img.shape[0]}x{img.shape[1]} frame; this run takes "
                    f"{size[0]}x{size[1]} frames (its training size), uint8 [{size[0]}, {size[1]}, 3]"
                )
            if min(img.shape[:2]) < 1:
                raise RequestError(f"obs.images.{view}: an empty {img.shape[0]}x{img.shape[1]} frame")
            shape = self.frame_shape or img.shape
            if img.shape != shape:
                raise RequestError(
                    f"obs.images.{view}: shape {list(img.shape)} differs from this episode's frames "
                    f"{list(shape)}; every camera and step must have one size"
                )
            self.frame_shape = shape
        return images

    def act(self, msg: dict, received_at: float) -> dict:
        """The action of the next step; plans (under the model lock) when the queue is empty."""
        if self.policy is None:
            raise RequestError(
                'act before reset: send {"type": "reset", "seed": ..., "instruction": ...} first'
            )
        if self.broken:
            raise RequestError(f"this episode failed at an earlier step ({self.broken}); send a reset")
        unknown = sorted(set(msg) - {"type", "obs"})
        if unknown:
            raise RequestError(f"act: unknown key(s) {unknown}; expected obs")
        frame_shape = self.frame_shape
        try:
            obs = self.check_obs(msg.get("obs"))
        except RequestError:
            self.frame_shape = frame_shape  # a refused step changes nothing
            raise
        policy = self.policy
        t = len(policy.history.timestamps)
        planning = policy.plans_at(t)
        decoded_at = time.perf_counter()
        try:
            # Planning runs the shared model: one session at a time. A queued action needs no lock.
            with self.model_lock if planning else contextlib.nullcontext():
                action = policy.act(obs)
        except Exception as err:
            self.broken = f"{type(err).__name__}: {err}"
            raise
        self._check_action(action, t)
        timing = {"decode_s": decoded_at - received_at, "encoders_s": 0.0, "vlm_s": 0.0, "action_head_s": 0.0}
        reply = {"type": "action", "t": t, "action": action, "planned": planning}
        if planning:
            timing.update({k: policy.last_timing[k] for k in ("encoders_s", "vlm_s", "action_head_s")})
            reply["chunk"] = policy.last_chunk  # [action_steps, A] as predicted, from step t on
        timing["server_s"] = time.perf_counter() - received_at
        reply["timing"] = timing
        reply["wants_frame"] = policy.wants_frame(t + 1)
        return reply

    def _check_action(self, action: np.ndarray, t: int) -> None:
        """NonFiniteAction (and a broken episode) for a NaN / inf action: never sent as a reply."""
        bad = int(np.count_nonzero(~np.isfinite(action)))
        if bad:
            self.broken = f"non-finite action at step {t}"
            raise NonFiniteAction(
                f"the policy's action at step {t} is non-finite ({bad} of {action.size} values NaN/inf): "
                "the model diverged or the state is far outside its training range; send a reset"
            )
