"""AdamW with GR00T's parameter groups and the warmup + cosine schedule of HF `TrainingArguments`."""

from __future__ import annotations

import math

import torch

from pvi_pipeline.schemas.run import TrainConfig


def make_optimizer(named_params: list[tuple[str, torch.nn.Parameter]], cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the trainable parameters, decay / no-decay split as HF `Trainer` does.

    HF `Trainer.get_decay_parameter_names` exempts biases and LayerNorm weights; here that is
    "name ends with bias or the tensor is 1-D" (every N1.5 norm weight is 1-D; the 2-D `b` of a
    CategorySpecificLinear is decayed, as HF decays it).
    """
    decay = [p for n, p in named_params if not (n.endswith("bias") or p.ndim < 2)]
    no_decay = [p for n, p in named_params if n.endswith("bias") or p.ndim < 2]
    groups = [
        {"params": decay, "weight_decay": cfg.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    # foreach=False: one kernel per tensor, the same arithmetic on every machine and rank.
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=tuple(cfg.betas), eps=cfg.eps, foreach=False)


def warmup_steps(cfg: TrainConfig) -> int:
    # HF TrainingArguments.get_warmup_steps: ceil(max_steps * warmup_ratio).
    return math.ceil(cfg.steps * cfg.warmup_ratio)


def make_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig) -> torch.optim.lr_scheduler.LambdaLR:
    """HF's own warmup + cosine schedule (linear from 0 over the warmup, half a cosine to 0)."""
    from transformers import get_cosine_schedule_with_warmup

    return get_cosine_schedule_with_warmup(optimizer, warmup_steps(cfg), cfg.steps)
