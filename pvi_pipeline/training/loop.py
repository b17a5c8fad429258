"""The training loop: one trainer for every method (the policy decides what trains).

Each step: next batch -> `policy.loss(batch)` -> backward (data parallel: DDP all-reduces the
gradient buckets during it) -> clip -> AdamW -> LR schedule. Checkpoints every `checkpoint_every`
steps, at the end, and when a pre-emption signal (or Ctrl-C) arrives. Resuming restores weights,
optimizer, scheduler, every RNG and the loader position, so a resumed run repeats the uninterrupted
one bit for bit.

A non-finite loss or gradient norm stops training before the optimizer step, so no NaN ever
reaches the weights or a checkpoint: the error names the step, the batch's samples (and which of
them carry non-finite inputs) and the last good checkpoint, and `failed.json` records it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist

from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas import keys
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training import distributed
from pvi_pipeline.training.checkpoint import (
    Checkpoint,
    capture_rng,
    last_checkpoint,
    restore_rng,
    save_checkpoint,
)
from pvi_pipeline.training.distributed import DistInfo
from pvi_pipeline.training.failure import record_failure
from pvi_pipeline.training.metrics import MetricsLog, plot_loss
from pvi_pipeline.training.optim import make_optimizer, make_scheduler
from pvi_pipeline.training.signals import PreemptionFlag

TRAINING_STATE_VERSION = 1


@dataclass
class LoopResult:
    step: int  # optimizer steps done in total
    preempted: bool
    last_loss: float | None
    checkpoint: Checkpoint | None
    data_wait_share: float  # share of wall time spent waiting for batches (this process)
    steps_per_s: float
    losses: list[float] = field(default_factory=list)  # per-step global loss, this session
    already_complete: bool = False  # --resume found the run finished: nothing was trained
    stop_signal: str | None = None  # the signal that pre-empted the run (SIGTERM, SIGINT, ...)


def to_device(batch: dict, device: torch.device) -> dict:
    """Move a (possibly nested) batch dict of tensors to `device`. A quantized feature
    (`cache.quantize.Quantized`: int8 codes + scales) moves as such and is dequantized there."""
    from pvi_pipeline.cache.quantize import Quantized

    out = {}
    for k, v in batch.items():
        if isinstance(v, dict):
            out[k] = to_device(v, device)
        elif isinstance(v, torch.Tensor):
            out[k] = v.to(device, non_blocking=True)
        elif isinstance(v, Quantized):
            out[k] = v.to(device, non_blocking=True).dequantize()
        else:
            out[k] = v
    return out


def _loss_count(batch: dict) -> float:
    """Number of supervised action steps in a batch: the flow-matching loss is a mean over these."""
    mask = batch.get(keys.B_ACTION_MASK)
    if mask is None:
        return float(next(v for v in batch.values() if isinstance(v, torch.Tensor)).shape[0])
    return float(mask.sum().item())


def train_loop(
    policy: torch.nn.Module,
    trainable: list[tuple[str, torch.nn.Parameter]],
    loader: Iterable[dict],
    cfg: TrainConfig,
    run_dir: Path,
    *,
    dist_info: DistInfo = DistInfo(),
    device: torch.device = torch.device("cpu"),
    save_weights: Callable[[], dict[str, torch.Tensor]] | None = None,
    checkpoint_metadata: dict[str, str] | None = None,
    resume_from: Checkpoint | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    locate_sample: Callable[[int, int], str] | None = None,
) -> LoopResult:
    """Train `policy` for `cfg.steps` optimizer steps (or until `stop_after` / a pre-emption signal).

    trainable:     the parameters AdamW updates (the method's trainable set), with names.
    loader:        yields batch dicts (`schemas.keys` names) of this rank's share of the global
                   batch; has `state_dict()` / `load_state_dict()` for exact resume.
    save_weights:  returns the tensors for `model.safetensors` (default: the trainable set).
    stop_after:    stop (with a checkpoint) after this many steps in total; for tests and benches.
    locate_sample: (episode, frame) -> where that sample is stored (unit, cache), for the error
                   of a non-finite step.

    Data parallel: each rank's loss is a masked mean over its own action steps; it is rescaled by
    (local count x world / global count) before the gradient average (DDP: sum over ranks / world),
    so the averaged gradient is that of the masked mean over the whole global batch, as in a
    single process. The policy is wrapped in DDP after the weights are restored (resume) and
    DDP's constructor makes every rank start from rank 0's weights.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_root = run_dir / "checkpoints"
    params = [p for _, p in trainable]
    optimizer = make_optimizer(trainable, cfg)
    scheduler = make_scheduler(optimizer, cfg)
    save_weights = save_weights or (lambda: {n: p.detach() for n, p in trainable})
    metadata = dict(checkpoint_metadata or {})

    start, elapsed0 = 0, 0.0
    if resume_from is not None:
        start, elapsed0 = _restore(resume_from, trainable, optimizer, scheduler, loader, dist_info, device)
    # after the restore: DDP broadcasts rank 0's (restored, hence identical) weights to every rank
    loss_fn = distributed.data_parallel_loss(policy, dist_info, device)
    reduced = distributed.reduced_parameters(policy, dist_info)

    use_bf16 = cfg.mixed_precision == "bf16" or (cfg.mixed_precision == "auto" and device.type == "cuda")
    autocast = (
        (lambda: torch.autocast(device_type=device.type, dtype=torch.bfloat16)) if use_bf16 else nullcontext
    )
    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    log = MetricsLog(
        run_dir, resume_step=start, enabled=dist_info.is_main, tensorboard=cfg.log == "tensorboard"
    )
    bar = _progress_bar(start, cfg.steps, enabled=progress and dist_info.is_main)

    noise_fn = _global_noise_fn(policy, cfg, dist_info)
    policy.train()
    iterator = iter(loader)
    losses: list[float] = []
    last_ckpt: Checkpoint | None = None
    wait_total = time_total = 0.0
    window_wait = window_time = 0.0
    window_steps = 0
    step = start
    preempted = False
    last_loss = None

    def checkpoint(at: int) -> Checkpoint | None:
        state = _training_state(at, optimizer, scheduler, loader, cfg, dist_info)
        state["elapsed_s"] = elapsed0 + time.perf_counter() - session_t0
        ck = None
        if dist_info.is_main:
            meta = {**metadata, "step": str(at)}
            ck = save_checkpoint(ckpt_root, at, save_weights(), meta, state)
            plot_loss(run_dir)
        distributed.barrier(dist_info)
        return ck

    session_t0 = time.perf_counter()
    with PreemptionFlag() as flag, _closing(bar, log):
        while step < end:
            t0 = time.perf_counter()
            batch = to_device(next(iterator), device)
            t1 = time.perf_counter()

            count = _loss_count(batch)
            global_count = distributed.all_sum(count, dist_info)
            with autocast():
                out = loss_fn(batch, **noise_fn(step, batch))
            loss, extra = out if isinstance(out, tuple) else (out, {})
            scale = count * dist_info.world_size / global_count if dist_info.enabled else 1.0
            optimizer.zero_grad(set_to_none=True)
            (loss.float() * scale).backward()  # DDP: gradients averaged over ranks when it returns
            distributed.check_reduced(reduced)
            grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=False)
            # global loss and (all-reduced) gradient norm: every rank takes the same decision
            step_loss = distributed.all_sum(float(loss.detach().float()) * count, dist_info) / global_count
            if not (math.isfinite(step_loss) and math.isfinite(float(grad_norm))):
                raise _non_finite_step(
                    step + 1, step_loss, float(grad_norm), batch, run_dir, dist_info, locate_sample
                )
            lr = optimizer.param_groups[0]["lr"]
            optimizer.step()
            scheduler.step()
            step += 1

            losses.append(step_loss)
            last_loss = step_loss
            t2 = time.perf_counter()
            wait_total += t1 - t0
            time_total += t2 - t0
            window_wait += t1 - t0
            window_time += t2 - t0
            window_steps += 1

            if step % cfg.log_every == 0 or step == end:
                row = {
                    "step": step,
                    "loss": step_loss,
                    "lr": lr,
                    "grad_norm": float(grad_norm),
                    "steps_per_s": window_steps / max(window_time, 1e-9),
                    "data_wait": window_wait / max(window_time, 1e-9),
                    "elapsed_s": elapsed0 + time.perf_counter() - session_t0,
                }
                # the policy's own metrics are this rank's; the loss above is the global one
                row.update({k: float(v) for k, v in (extra or {}).items() if k not in row and _is_scalar(v)})
                log.log(row)
                window_wait = window_time = 0.0
                window_steps = 0
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    loss=f"{step_loss:.4f}",
                    lr=f"{lr:.2e}",
                    wait=f"{100 * wait_total / max(time_total, 1e-9):.1f}%",
                )

            preempted = distributed.any_rank(flag.requested, dist_info)
            if preempted or step % cfg.checkpoint_every == 0 or step == end:
                last_ckpt = checkpoint(step)
            if preempted:
                break

    return LoopResult(
        step=step,
        preempted=preempted,
        last_loss=last_loss,
        checkpoint=last_ckpt,
        data_wait_share=wait_total / max(time_total, 1e-9),
        steps_per_s=len(losses) / max(time_total, 1e-9),
        losses=losses,
        stop_signal=flag.signal_name if preempted else None,
    )


@contextmanager
def _closing(bar, log: MetricsLog):
    """Closes the progress bar and the metrics log however the loop ends (an error included)."""
    try:
        yield
    finally:
        if bar is not None:
            bar.close()
        log.close()


def _non_finite_step(
    at: int,
    loss: float,
    grad_norm: float,
    batch: dict,
    run_dir: Path,
    info: DistInfo,
    locate_sample: Callable[[int, int], str] | None,
) -> UserError:
    """The error (recorded in failed.json) of a step whose loss or gradient is not finite."""
    values = (("loss", loss), ("gradient norm", grad_norm))
    reason = "non-finite " + " and ".join(f"{name} {v}" for name, v in values if not math.isfinite(v))
    last = last_checkpoint(run_dir / "checkpoints")
    kept = f"the last good checkpoint is {last.path} (step {last.step})" if last else "no checkpoint yet"
    if _non_finite_rows(batch):
        advice = "the cache holds non-finite values: re-extract those episodes, then --resume continues"
    else:
        advice = "the training diverged: start over with a lower --lr (--overwrite)"
    rank = f" (rank {info.rank}'s share)" if info.enabled else ""
    message = (
        f"{run_dir}: step {at}: {reason}; training stopped before the update (nothing of this step is "
        f"saved); {kept}; batch{rank}: {describe_batch(batch, locate_sample)}; {advice}"
    )
    if info.is_main:
        record_failure(run_dir, at, reason, message, last.path.name if last is not None else None)
    return UserError(message)


def describe_batch(
    batch: dict, locate_sample: Callable[[int, int], str] | None = None, limit: int = 8
) -> str:
    """The batch's samples grouped by where they are stored (unit, cache, episode, task), and the
    samples whose inputs are not finite, in one line."""
    episodes, frames = batch.get(keys.B_EPISODE_INDEX), batch.get(keys.B_FRAME_INDEX)
    if episodes is None or frames is None:
        return "its samples carry no episode / frame index"
    tasks = batch.get(keys.B_TASK_INDEX)
    rows = list(zip(episodes.tolist(), frames.tolist(), strict=True))
    task_of = tasks.tolist() if tasks is not None else [None] * len(rows)
    groups: dict[tuple, list[int]] = {}
    for (episode, frame), task in zip(rows, task_of, strict=True):
        where = locate_sample(episode, frame) if locate_sample is not None else ""
        groups.setdefault((where, episode, task), []).append(frame)
    parts = []
    for (where, episode, task), group in list(groups.items())[:limit]:
        about = f"episode {episode}" + (f", task {task}" if task is not None else "")
        head = f"{where} ({about})" if where else about
        parts.append(f"{head} frames {', '.join(str(f) for f in sorted(group))}")
    more = f" (+{len(groups) - limit} more)" if len(groups) > limit else ""
    listing = f"{len(rows)} samples: {'; '.join(parts)}{more}"
    bad = _non_finite_rows(batch)
    if not bad:
        return f"{listing}; every input is finite"
    culprits = ", ".join(
        f"episode {rows[r][0]} frame {rows[r][1]} in {'/'.join(names)}"
        for r, names in list(bad.items())[:limit]
    )
    return f"{listing}; non-finite inputs: {culprits}"


def _non_finite_rows(batch: dict, prefix: str = "") -> dict[int, list[str]]:
    """{batch row: names of the float inputs with a NaN or inf in that row}."""
    found: dict[int, list[str]] = {}
    for name, value in batch.items():
        if isinstance(value, dict):
            for row, names in _non_finite_rows(value, f"{prefix}{name}.").items():
                found.setdefault(row, []).extend(names)
        elif isinstance(value, torch.Tensor) and value.is_floating_point() and value.ndim >= 1:
            finite = torch.isfinite(value.detach()).reshape(value.shape[0], -1).all(dim=1)
            for row in (~finite).nonzero().flatten().tolist():
                found.setdefault(row, []).append(prefix + name)
    return dict(sorted(found.items()))


def _global_noise_fn(policy, cfg: TrainConfig, info: DistInfo):
    """Flow-matching noise and time drawn per *global* batch, each rank taking its own rows.

    When `policy.loss` accepts `noise` / `t`, they are drawn from a generator seeded by
    (seed, step) for the whole global batch and sliced by rank: a 2-rank run then sees exactly
    the noise of a 1-rank run of the same global batch (the loader's rank shards are contiguous
    slices of the global batch), and a resumed run the noise of the uninterrupted one without
    relying on RNG state. Otherwise the policy draws its own noise from the global RNG (which
    checkpoints save and restore).
    """
    import inspect

    try:
        params = inspect.signature(policy.loss).parameters
    except (TypeError, ValueError):
        params = {}
    takes = ("noise" in params and "t" in params) or any(p.kind is p.VAR_KEYWORD for p in params.values())
    head_cfg = getattr(policy, "cfg", None) or getattr(getattr(policy, "head", None), "cfg", None)
    if not (takes and hasattr(head_cfg, "max_action_dim") and hasattr(head_cfg, "action_horizon")):
        return lambda step, batch: {}
    from pvi_pipeline.models.flow_matching import sample_time

    noise_shape = (head_cfg.action_horizon, head_cfg.max_action_dim)

    def draw(step: int, batch: dict) -> dict:
        local = batch[keys.B_ACTION].shape[0]
        total = local * info.world_size
        device = batch[keys.B_ACTION].device
        g = torch.Generator().manual_seed((cfg.seed * 1_000_003 + step) % 2**63)
        noise = torch.randn((total, *noise_shape), generator=g)
        t = sample_time(
            total,
            alpha=head_cfg.noise_beta_alpha,
            beta=head_cfg.noise_beta_beta,
            noise_s=head_cfg.noise_s,
            generator=g,
        )
        rows = slice(info.rank * local, (info.rank + 1) * local)
        return {"noise": noise[rows].to(device), "t": t[rows].to(device)}

    return draw


def _is_scalar(v) -> bool:
    return isinstance(v, int | float) or (isinstance(v, torch.Tensor) and v.numel() == 1)


def _progress_bar(start: int, total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)


def _gather(obj, info: DistInfo) -> list:
    if not info.enabled:
        return [obj]
    out: list = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def _training_state(step, optimizer, scheduler, loader, cfg: TrainConfig, info: DistInfo) -> dict:
    """Everything besides the weights that an exact resume needs, from every rank."""
    loader_state = loader.state_dict() if hasattr(loader, "state_dict") else None
    return {
        "version": TRAINING_STATE_VERSION,
        "step": step,
        "world_size": info.world_size,
        "batch_size": cfg.batch_size,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "rng": _gather(capture_rng(), info),
        "loader": _gather(loader_state, info),
    }


def _restore(
    ckpt: Checkpoint, trainable, optimizer, scheduler, loader, info: DistInfo, device
) -> tuple[int, float]:
    weights = ckpt.load_weights("cpu")
    names = {n for n, _ in trainable}
    missing = sorted(names - set(weights))
    if missing:
        raise UserError(
            f"{ckpt.model_file}: checkpoint lacks trainable tensors {missing[:5]} ({len(missing)} in all)"
        )
    with torch.no_grad():
        for n, p in trainable:
            if weights[n].shape != p.shape:
                raise UserError(
                    f"{ckpt.model_file}: tensor {n} has shape {tuple(weights[n].shape)}, model expects {tuple(p.shape)}"
                )
            p.copy_(weights[n].to(p.device, p.dtype))
    state = ckpt.load_training_state()
    if state["world_size"] != info.world_size:
        raise UserError(
            f"{ckpt.state_file}: checkpoint was written by {state['world_size']} data-parallel ranks, this run has "
            f"{info.world_size}; an exact resume needs the same --nproc-per-node"
        )
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    restore_rng(state["rng"][info.rank])
    if state["loader"][info.rank] is not None and hasattr(loader, "load_state_dict"):
        loader.load_state_dict(state["loader"][info.rank])
    return int(state["step"]), float(state.get("elapsed_s", 0.0))
