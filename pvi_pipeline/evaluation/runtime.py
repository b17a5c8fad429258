"""Policy runtime: a trained run driven online, fed exactly as extract fed the trainer.

    policy = RunPolicy.from_run("runs/pvi", action_steps=8, sample_steps=4)
    policy.reset(env, task, seed)
    action = policy.act(obs)        # float32[14], absolute joint targets

Per env step the runtime appends each view's frame to a `FrameHistory` stamped at the env fps
(the dataset fps: demos record at the env rate). When its action queue is empty it plans: the
window of the current step comes from `data.windows.window_frame_indices` over the history
timestamps, the encoders and the VLM run on it as `cache.features.extract_episode_features`
runs them (same view order, same [B, V, T, H, W, 3] layout, the anchor frame for the VLM), the
state is normalized with the run's stats, `policy.sample` draws an action chunk with K Euler
steps, and the first `action_steps` actions (unnormalized) are executed before planning again.

With `ensemble` (ACT's temporal ensembling, Zhao et al. 2023) a chunk is still sampled every
`action_steps` steps, but the action executed at step t is the weighted mean of what every stored
chunk that covers t predicts for t, weights exp(-ensemble * i) with i = 0 the oldest chunk (ACT:
m = 0.01, one chunk per step). Overlapping plans smooth the hand-offs between chunks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas import keys
from pvi_pipeline.schemas.keys import view_order


@dataclass
class FrameHistory:
    """Frames seen so far, one entry per env step, stamped t / fps (float32, as datasets store them).

    Keeps only the frames a window can still reach: (num_frames - 1) / sample_fps seconds back,
    plus a margin of two frames for the nearest-frame rounding.
    """

    fps: float
    lookback_s: float
    timestamps: list[float] = field(default_factory=list)
    frames: dict[int, np.ndarray] = field(default_factory=dict)  # step -> uint8 [V, H, W, 3]
    views: list[str] | None = None

    def append(self, images: dict[str, np.ndarray]) -> int:
        """Add the next step (its frame, or no frame when `images` is empty: a step the env did
        not render because no window uses it); returns its index t."""
        t = len(self.timestamps)
        self.timestamps.append(step_timestamp(t, self.fps))
        if images:
            if self.views is None:
                self.views = view_order(images)
            self.frames[t] = np.stack([images[v] for v in self.views])  # [V, H, W, 3]
        keep_from = t - math.ceil(self.lookback_s * self.fps) - 2
        for old in [i for i in self.frames if i < keep_from]:
            del self.frames[old]
        return t

    def clip(self, indices: np.ndarray) -> np.ndarray:
        """uint8 [V, T, H, W, 3] of the given step indices."""
        missing = [int(i) for i in indices if int(i) not in self.frames]
        if missing:
            raise RuntimeError(
                f"frames of steps {missing} were not rendered or kept, but a window needs them"
            )
        return np.stack([self.frames[int(i)] for i in indices], axis=1)


def step_timestamp(t: int, fps: float) -> float:
    """Timestamp of env step t as a dataset stores it (float32 seconds)."""
    return float(np.float32(t / fps))


def online_features(
    history: FrameHistory, t: int, encoders: list, vlm, window_spec, instruction: str, timing=None
) -> dict[str, torch.Tensor]:
    """Features of anchor step `t` from the history: {enc.name: [1, N, d_E]}, and with a VLM
    `vl_embs` [1, S, D] + `vl_mask` [1, S]. The batch-of-one analogue of extract's loop body.

    timing: a dict that, when given, receives the wall seconds of the aux encoders (window gather
    included) as "encoders_s" and of the VLM as "vlm_s" (`pvi-pipeline serve` reports them)."""
    from pvi_pipeline.data.windows import window_frame_indices

    start = time.perf_counter()
    idx = window_frame_indices(np.asarray(history.timestamps, dtype=np.float32), t, window_spec)  # [T]
    out: dict[str, torch.Tensor] = {}
    if encoders:
        clip = torch.from_numpy(np.ascontiguousarray(history.clip(idx)[None]))  # [1, V, T, H, W, 3]
        for enc in encoders:
            out[enc.name] = enc.encode(clip)  # [1, N, d_E]
    middle = _synced_clock(timing)
    if vlm is not None:
        current = torch.from_numpy(np.ascontiguousarray(history.clip([t])[:, 0][None]))  # [1, V, H, W, 3]
        out[keys.B_VL_EMBS], out[keys.B_VL_MASK] = vlm.encode(current, [instruction])
    if timing is not None:
        timing["encoders_s"], timing["vlm_s"] = middle - start, _synced_clock(timing) - middle
    return out


def _synced_clock(timing) -> float:
    """perf_counter after the queued GPU work, when timings are wanted (CUDA kernels run async)."""
    if timing is not None and torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter()


def _encoder_source(spec: dict, name: str, recorded_in: str) -> tuple[str, str | None]:
    """(preset or folder to load, checkpoint folder or None) of a recorded spec."""
    source = spec.get("preset") or spec.get("checkpoint")
    if not source:
        raise UserError(
            f"encoder {name} recorded in {recorded_in}: no preset name and no checkpoint folder in its spec; "
            f"eval cannot tell which weights to load"
        )
    return source, spec.get("checkpoint") or None


def _load_encoder_from_spec(spec: dict, device: str, recorded_in: str = "the cache"):
    """The frozen encoder a cache was built with, from its recorded spec; identity checked.

    recorded_in: where `spec` was read (named in the error when the loaded weights differ).
    """
    from pvi_pipeline.encoders import load_encoder

    source, checkpoint = _encoder_source(spec, spec.get("name", "encoder"), recorded_in)
    enc = load_encoder(
        source,
        checkpoint=checkpoint,
        device=device,
        dtype=getattr(torch, spec["out_dtype"]),
        pool=int(spec.get("pool", 1)),
        last_tubelet_only=bool(spec.get("last_tubelet_only", False)),
    )
    check_identity(spec, enc.spec, enc.name, recorded_in)
    return enc


def _load_vlm_from_spec(spec: dict, device: str, recorded_in: str = "the cache"):
    from pvi_pipeline.encoders import load_vlm

    source, checkpoint = _encoder_source(spec, "vlm", recorded_in)
    vlm = load_vlm(source, checkpoint=checkpoint, device=device, dtype=getattr(torch, spec["out_dtype"]))
    check_identity(spec, vlm.spec, "vlm", recorded_in)
    return vlm


def check_identity(recorded: dict, loaded, name: str, recorded_in: str) -> None:
    """UserError when the loaded encoder's weights identity differs from the recorded one.

    recorded: the spec dict of the cache/run (identity "" = unknown, nothing to check)
    loaded:   the loaded encoder's spec (`EncoderSpec` / `VLMSpec`), with `.identity`, `.checkpoint`
    """
    want = recorded.get("identity") or ""
    if want and loaded.identity != want:
        raise UserError(
            f"encoder {name}: the weights loaded from {loaded.checkpoint} have identity {loaded.identity}, "
            f"but {recorded_in} records {want} (the encoder the features were cached with); "
            f"eval needs the same frozen encoder: set $PVI_CHECKPOINT_DIR to the folder holding those weights"
        )


# `RunPolicy.session(ensemble=SAME)`: keep the base policy's setting (None means "off").
SAME = object()


class RunPolicy:
    """A trained run as an `EvalPolicy` (see `policies.py`)."""

    needs_images = True
    env_state_dim = 0  # low-dim runs (set by from_run): also feed obs["environment_state"]
    checkpoint: dict | None = None  # from_run: {"step", "weights_sha256"} of the weights loaded

    def __init__(
        self,
        policy,
        stats: dict,
        window_spec,
        encoders: list,
        vlm,
        *,
        action_steps: int,
        sample_steps: int,
        ensemble: float | None = None,
        name: str = "run",
        device: str = "cpu",
    ):
        horizon = window_spec.action_horizon
        if not 1 <= action_steps <= horizon:
            raise UserError(
                f"--action-steps {action_steps}: must be between 1 and the action horizon {horizon}"
            )
        self.policy, self.stats, self.window = policy, stats, window_spec
        self.encoders, self.vlm = encoders, vlm
        if ensemble is not None and ensemble < 0:
            raise UserError(f"--temporal-ensemble {ensemble}: the weight decay m must be >= 0 (ACT: 0.01)")
        self.action_steps, self.sample_steps, self.ensemble = action_steps, sample_steps, ensemble
        self.name, self.device = name, torch.device(device)
        self.plan_s: list[float] = []  # wall time of each planning call (encoders + sampling)
        self.storage: dict[str, str] = {}  # feature -> quantized storage of the training cache

    @classmethod
    def from_run(
        cls,
        run_dir: str | Path,
        *,
        action_steps: int,
        sample_steps: int = 4,
        ensemble: float | None = None,
        device: str = "cpu",
        step: int | None = None,
    ):
        """The run at its last checkpoint, or at `step` (eval pins the step it recorded)."""
        from pvi_pipeline.data.windows import WindowSpec
        from pvi_pipeline.training.run import CONFIG_FILE, load_run

        run = load_run(run_dir, device=device, step=step)
        aux = list(run.config.get("aux") or run.encoders)
        recorded_in = f"run {run_dir} ({Path(run_dir) / CONFIG_FILE}, from training cache {run.fingerprint})"
        encoders = [_load_encoder_from_spec(run.encoders[name], device, recorded_in) for name in aux]
        vlm = _load_vlm_from_spec(run.vlm, device, recorded_in) if run.vlm else None
        policy = cls(
            run.policy,
            run.stats,
            WindowSpec.from_dict(run.window),
            encoders,
            vlm,
            action_steps=action_steps,
            sample_steps=sample_steps,
            ensemble=ensemble,
            name=Path(run_dir).name,
            device=device,
        )
        policy.env_state_dim = int(run.config["head"].get("env_state_dim", 0))
        policy.storage = dict(run.config.get("storage") or {})
        policy.checkpoint = run.checkpoint.identity()  # {"step", "weights_sha256"}
        return policy

    def session(
        self, *, action_steps: int | None = None, sample_steps: int | None = None, ensemble=SAME
    ) -> RunPolicy:
        """A fresh policy sharing this one's loaded model, encoders, VLM and stats, with its own
        history, action queue, sampler generator and `plan_s` (call `reset` before `act`).
        `pvi-pipeline serve` keeps one per client; the shared modules are only read.
        ensemble: a weight decay m, or None (chunks as predicted); SAME keeps this policy's."""
        other = type(self)(
            self.policy,
            self.stats,
            self.window,
            self.encoders,
            self.vlm,
            action_steps=action_steps or self.action_steps,
            sample_steps=sample_steps or self.sample_steps,
            ensemble=self.ensemble if ensemble is SAME else ensemble,
            name=self.name,
            device=str(self.device),
        )
        other.env_state_dim = self.env_state_dim
        other.storage = self.storage
        other.checkpoint = self.checkpoint
        return other

    def reset(self, env, task, seed: int) -> None:
        self.history = FrameHistory(
            fps=env.fps, lookback_s=(self.window.num_frames - 1) / self.window.sample_fps
        )
        self.queue: list[np.ndarray] = []
        self.chunks: list[tuple[int, np.ndarray]] = []  # ensemble: (plan step, full chunk [H, A])
        self._windows: dict[int, set[int]] = {}  # plan step -> the steps its window reads
        # The sampler's noise is seeded by the rollout seed: a rollout is the same on any worker.
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed))

    def wants_frame(self, t: int) -> bool:
        """Whether the frame of step t is read by the window of this or a later plan (plans run
        at steps 0, A, 2A, ...; a window reaches (T - 1) / sample_fps seconds back). The rollout
        renders only those (same actions: tested): one frame per plan without aux encoders
        (1 in 8 at A = 8); with 8-frame 4 fps windows 88 % of a 400-step rollout's frames at
        A = 8, 39 % at A = 5 (steps 12.5 apart line up with fewer plan steps)."""
        from pvi_pipeline.data.windows import window_frame_indices

        fps, a = self.history.fps, self.action_steps
        if not self.encoders:  # only the VLM: the current frame of each plan
            return t % a == 0
        reach = math.ceil(self.history.lookback_s * fps) + 2
        for p in range(-(-t // a) * a, t + reach + 1, a):  # plan steps that can reach back to t
            if p not in self._windows:
                stamps = np.asarray([step_timestamp(i, fps) for i in range(p + 1)], dtype=np.float32)
                self._windows[p] = set(window_frame_indices(stamps, p, self.window).tolist())
            if t in self._windows[p]:
                return True
        return False

    def plans_at(self, t: int) -> bool:
        """Whether `act` at step t samples a new chunk (every `action_steps` steps; without
        ensembling, when the queue of the last chunk is used up)."""
        if self.ensemble is not None:
            return t % self.action_steps == 0
        return not self.queue

    def act(self, obs: dict) -> np.ndarray:
        t = self.history.append(obs["images"])
        if self.ensemble is not None:
            return self._ensembled(obs, t)
        if not self.queue:
            self.queue = list(self.plan(obs, t))
        return self.queue.pop(0)

    def _ensembled(self, obs: dict, t: int) -> np.ndarray:
        if t % self.action_steps == 0:
            self.chunks.append((t, self.plan(obs, t, full=True)))
        self.chunks = [(t0, c) for t0, c in self.chunks if t - t0 < len(c)]  # oldest first
        preds = np.stack([c[t - t0] for t0, c in self.chunks])  # [n, A]
        w = np.exp(-self.ensemble * np.arange(len(preds)))
        return ((w[:, None] * preds).sum(0) / w.sum()).astype(np.float32)

    def batch(self, obs: dict, t: int, timing: dict | None = None) -> dict:
        """The policy input for step t, keyed and shaped as the cache loader's batches (B = 1).
        timing: see `online_features`."""
        from pvi_pipeline.data.stats import normalize

        feats = online_features(
            self.history, t, self.encoders, self.vlm, self.window, obs["instruction"], timing=timing
        )
        if self.storage:  # what the cache gave the policy in training
            from pvi_pipeline.cache.quantize import roundtrip

            for name, storage in self.storage.items():
                feats[name] = roundtrip(feats[name], storage)
        state = normalize(np.asarray(obs["state"], dtype=np.float32)[None], self.stats["state"])  # [1, S]
        batch = {
            keys.B_STATE: torch.as_tensor(np.asarray(state, dtype=np.float32), device=self.device),
            keys.B_EMBODIMENT: torch.zeros(1, dtype=torch.long, device=self.device),
            keys.B_AUX: {enc.name: feats[enc.name].to(self.device) for enc in self.encoders},
        }
        if self.vlm is not None:
            batch[keys.B_VL_EMBS] = feats[keys.B_VL_EMBS].to(self.device)
            batch[keys.B_VL_MASK] = feats[keys.B_VL_MASK].to(self.device)
        if self.env_state_dim:  # low-dim mode: the object poses, normalized as training saw them
            env = np.asarray(obs["environment_state"], dtype=np.float32)[None]  # [1, E]
            if env.shape[1] != self.env_state_dim:
                raise UserError(
                    f"run {self.name} was trained on environment_state of {self.env_state_dim} dims, "
                    f"this task's env gives {env.shape[1]}; evaluate it on the task it was trained on"
                )
            env = normalize(env, self.stats["environment_state"]).astype(np.float32)
            batch[keys.B_ENV_STATE] = torch.as_tensor(env, device=self.device)
        return batch

    @torch.no_grad()
    def plan(self, obs: dict, t: int, full: bool = False) -> np.ndarray:
        """float32 [action_steps, A]: the first actions of a freshly sampled chunk, unnormalized
        (full: the whole chunk [H, A]).

        Sets `last_timing`: wall seconds of the aux encoders, the VLM and the action head
        (state normalization, K Euler steps, unnormalize) and their total "plan_s"; and
        `last_chunk`: the first `action_steps` actions as predicted (before any ensembling)."""
        from pvi_pipeline.data.stats import unnormalize

        start, timing = time.perf_counter(), {}
        batch = self.batch(obs, t, timing=timing)
        chunk = self.policy.sample(batch, steps=self.sample_steps, generator=self.generator)  # [1, H, A]
        actions = unnormalize(chunk[0].float().cpu().numpy(), self.stats["action"])
        end = time.perf_counter()
        # Everything but the features (state normalization inside batch() too) is the head's.
        timing["action_head_s"] = end - start - timing["encoders_s"] - timing["vlm_s"]
        timing["plan_s"] = end - start
        self.last_timing = timing
        self.plan_s.append(end - start)
        self.last_chunk = np.asarray(actions[: self.action_steps], dtype=np.float32)
        return np.asarray(actions if full else actions[: self.action_steps], dtype=np.float32)
