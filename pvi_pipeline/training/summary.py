"""The lines `train` prints before its progress bar: what is about to run, on what, where.

A user should see from these alone whether the run reads the data, trains the parameters and uses
the machine they meant, before minutes of training go by.
"""

from __future__ import annotations

from pathlib import Path

import torch


def _count(n: float) -> str:
    for unit, size in (("B", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    return str(int(n))


def run_summary(
    cfg,
    record,
    policy: torch.nn.Module,
    trainable: list[tuple[str, torch.nn.Parameter]],
    samples_per_cache: list[int],
    device: torch.device,
    world_size: int,
    resume_step: int | None,
) -> str:
    """A few aligned lines: run, data, model, schedule, device (see `train --help` for the flags)."""
    n_train = sum(p.numel() for _, p in trainable)
    n_total = sum(p.numel() for p in policy.parameters())
    samples = sum(samples_per_cache)
    caches = ", ".join(f"{Path(c).name} ({n:,})" for c, n in zip(cfg.caches, samples_per_cache, strict=True))
    head = record.head
    vlm = "VLM tokens" + (" (+ learned positions)" if head.get("vl_positions") else "")
    inputs = ["state", vlm] + (["environment_state"] if head.get("env_state_dim") else []) + list(record.aux)
    if head.get("env_state_estimate"):
        readout = head.get("env_estimator", "attention")
        inputs.append(
            f"environment_state estimated from the VLM tokens ({readout} readout, its MSE added to the loss)"
        )
    start = f"resuming at step {resume_step}" if resume_step else "from step 0"
    base = f", init {cfg.init}" if cfg.init else ""
    threads = f", {torch.get_num_threads()} threads" if device.type == "cpu" else ""
    focus = ""
    if cfg.focus_frames:
        start, end = cfg.focus_frames
        focus = f"; frames {start}..{end - 1} of each episode drawn {cfg.focus_repeat}x as often"
    return "\n".join(
        [
            f"train {cfg.method} ({cfg.preset} preset{base}) -> {cfg.out}",
            f"  data      {samples:,} samples from {caches}{focus}",
            f"  inputs    {', '.join(inputs)}",
            f"  params    {_count(n_train)} trainable of {_count(n_total)} ({100 * n_train / max(n_total, 1):.1f} %)",
            f"  schedule  {cfg.steps:,} steps x batch {cfg.batch_size} = {cfg.steps * cfg.batch_size / max(samples, 1):.1f} "
            f"epochs, lr {cfg.lr:g} (warmup {100 * cfg.warmup_ratio:.0f} %, cosine), {start}",
            f"  device    {device}{threads}, {world_size} rank{'s' if world_size > 1 else ''}; logs: "
            f"metrics.jsonl{' + tb/' if cfg.log == 'tensorboard' else ''}",
        ]
    )
