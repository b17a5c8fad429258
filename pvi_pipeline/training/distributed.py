"""Data parallel under `torchrun`: rank and world size read once, gradients averaged by DDP.

The policies train through `policy.loss(batch)`, not `forward`; `LossModule` is a `forward` that
calls `policy.loss`, and `data_parallel_loss` wraps it in `DistributedDataParallel`, whose
autograd hooks all-reduce each gradient bucket as soon as it is ready, so the communication
overlaps the rest of the backward. A single process calls `policy.loss` itself (no wrapper).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: torch.device) -> DistInfo:
    """Join the torchrun process group if launched by torchrun (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    info = DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return info


def shutdown_distributed(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


class LossModule(torch.nn.Module):
    """`forward(batch, **kw)` is `policy.loss(batch, **kw)`: the call DDP's hooks wrap."""

    def __init__(self, policy: torch.nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict, **kwargs):
        return self.policy.loss(batch, **kwargs)


def data_parallel_loss(policy: torch.nn.Module, info: DistInfo, device: torch.device) -> Callable:
    """The callable the loop computes the loss with: `policy.loss` itself in a single process,
    else `policy` behind `LossModule` in `DistributedDataParallel` (gloo on CPU, NCCL on CUDA).

    Wrap after the weights are final (fresh or restored from a checkpoint): the constructor
    broadcasts rank 0's parameters, which every rank already holds, so a resume stays bit-exact.
    DDP reduces the parameters with requires_grad (the method's trainable set; frozen ones are
    left alone) to their mean over ranks, as the loop's loss scale expects (it divides by the
    world size before the sum: for 2, 4, 8 ... ranks the same bits as the old sum-then-divide).

    find_unused_parameters=False: every method's loss uses its whole trainable set each step
    (what the method does not use, it freezes), so no per-step graph walk is needed; a trainable
    parameter left without a gradient would be missed by the all-reduce, which
    `check_reduced` turns into an error before the optimizer steps. Buffers are broadcast once,
    at construction, not before every forward: the policies hold none that training changes.
    Gradients live in the communication buckets (gradient_as_bucket_view), not in a second copy.
    """
    if not info.enabled:
        return policy.loss
    cuda = device.type == "cuda"
    index = (device.index if device.index is not None else torch.cuda.current_device()) if cuda else None
    return torch.nn.parallel.DistributedDataParallel(
        LossModule(policy),
        device_ids=[index] if cuda else None,
        output_device=index,
        forward_sync_buffers=False,
        find_unused_parameters=False,
        gradient_as_bucket_view=True,
    )


def reduced_parameters(policy: torch.nn.Module, info: DistInfo) -> list[tuple[str, torch.nn.Parameter]]:
    """The named parameters DDP all-reduces (those with requires_grad); none in a single process."""
    if not info.enabled:
        return []
    return [(n, p) for n, p in policy.named_parameters() if p.requires_grad]


def check_reduced(reduced: list[tuple[str, torch.nn.Parameter]]) -> None:
    """After backward under DDP: every parameter DDP reduces got a gradient (else it went
    un-averaged this step and DDP fails the next one); raise, naming them, before the update."""
    missing = [n for n, p in reduced if p.grad is None]
    if missing:
        raise RuntimeError(
            f"data parallel: {len(missing)} trainable parameters got no gradient this step "
            f"({', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''}); the method must freeze "
            "what its loss does not use (requires_grad False), or DDP cannot average their gradients"
        )


def all_sum(value: float, info: DistInfo) -> float:
    """Sum of a scalar over ranks (float64, so it is exact for counts)."""
    if not info.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t.item())


def any_rank(flag: bool, info: DistInfo) -> bool:
    """True on every rank if it is True on any (so all ranks stop at the same step)."""
    if not info.enabled:
        return flag
    t = torch.tensor([1 if flag else 0], dtype=torch.int64)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()
