"""Data-parallel step time: DistributedDataParallel (what the trainer runs) vs the hand-written
bucketed all-reduce after backward (what it ran before), on gloo, same model and batches.

    python bench/bench_ddp.py                                  # tiny PVI head, 2 ranks, 20 steps
    python bench/bench_ddp.py --preset wide --batch-size 16 --steps 40
    python bench/bench_ddp.py --preset tiny --steps 3 --warmup 1   # smoke check

Each rank builds the same policy twice (same seed): one trained through
`distributed.data_parallel_loss` (DDP over `policy.loss`, gradients all-reduced bucket by bucket
during backward), one through `policy.loss` + `_hand_average_gradients` (a private copy of the old
trainer's function: one bucketed all-reduce after backward). A timed step is the trainer's step:
loss -> backward -> gradient average -> clip -> AdamW. The two alternate step by step (order
swapped each round, barrier before each step) so load drift on a shared box hits both alike;
each rank draws its own batches, the same for both variants. At the end the two copies' weights
are compared: with a power-of-two world size DDP's divide-then-sum equals the old sum-then-divide
bit for bit, so the max |diff| should be 0.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_train import WIDE  # noqa: E402  (tiny, 4x wider DiT, twice as deep)

AUX_DIM, AUX_TOKENS, VL_TOKENS = 48, 24, 16

# the old trainer's bucket size: ~100 MB of fp32 per all-reduce
_HAND_BUCKET_NUMEL = 25_000_000


def _hand_average_gradients(params: list[torch.nn.Parameter], world_size: int) -> None:
    """The pre-DDP trainer's gradient average: grad <- mean over ranks, in flat buckets after backward."""
    grads = [p.grad for p in params if p.grad is not None]
    bucket: list[torch.Tensor] = []
    numel = 0
    for g in grads + [None]:
        if g is not None:
            bucket.append(g)
            numel += g.numel()
        if bucket and (g is None or numel >= _HAND_BUCKET_NUMEL):
            flat = torch.cat([b.reshape(-1) for b in bucket])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            flat /= world_size
            offset = 0
            for b in bucket:
                b.copy_(flat[offset : offset + b.numel()].view_as(b))
                offset += b.numel()
            bucket, numel = [], 0


def make_policy(args):
    from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead, make_method

    torch.manual_seed(0)
    name, overrides = ("tiny", WIDE) if args.preset == "wide" else (args.preset, {})
    cfg = ActionHeadConfig.preset(name, **overrides)
    head = FlowMatchingActionHead(cfg)
    if args.method == "base":
        head.requires_grad_(True)
        return head, list(head.named_parameters())
    policy = make_method(args.method, head, aux_dims={"vjepa2": AUX_DIM})
    return policy, policy.trainable_named_parameters()


def make_batches(head_cfg, batch_size: int, rank: int, n: int) -> list[dict]:
    """`n` synthetic batches of this rank's share, with the flow-matching noise and time fixed."""
    from pvi_pipeline.models.flow_matching import sample_time
    from pvi_pipeline.schemas import keys

    out = []
    for i in range(n):
        g = torch.Generator().manual_seed(1000 * rank + i)
        B, H = batch_size, head_cfg.action_horizon
        mask = torch.ones(B, H, dtype=torch.bool)
        mask[0, H // 2 :] = False
        batch = {
            keys.B_STATE: torch.randn(B, head_cfg.state_dim, generator=g),
            keys.B_ACTION: torch.randn(B, H, head_cfg.action_dim, generator=g),
            keys.B_ACTION_MASK: mask,
            keys.B_VL_EMBS: torch.randn(B, VL_TOKENS, head_cfg.backbone_embedding_dim, generator=g),
            keys.B_VL_MASK: torch.ones(B, VL_TOKENS, dtype=torch.bool),
            keys.B_AUX: {"vjepa2": torch.randn(B, AUX_TOKENS, AUX_DIM, generator=g)},
        }
        noise = torch.randn(B, H, head_cfg.max_action_dim, generator=g)
        t = sample_time(
            B,
            alpha=head_cfg.noise_beta_alpha,
            beta=head_cfg.noise_beta_beta,
            noise_s=head_cfg.noise_s,
            generator=g,
        )
        out.append((batch, {"noise": noise, "t": t}))
    return out


class Variant:
    """One copy of the policy with its optimizer, trained one way."""

    def __init__(self, args, info, ddp: bool):
        from pvi_pipeline.training import distributed

        self.policy, trainable = make_policy(args)
        self.policy.train()
        self.params = [p for _, p in trainable]
        self.opt = torch.optim.AdamW(self.params, lr=1e-4, weight_decay=1e-5)
        self.info, self.ddp = info, ddp
        self.loss_fn = distributed.data_parallel_loss(self.policy, info, torch.device("cpu")) if ddp else None
        self.times: list[float] = []

    def step(self, batch: dict, fixed: dict, seed: int) -> None:
        torch.manual_seed(seed)  # the same dropout draws for both variants
        dist.barrier()
        t0 = time.perf_counter()
        out = (self.loss_fn if self.ddp else self.policy.loss)(batch, **fixed)
        loss = out[0] if isinstance(out, tuple) else out
        self.opt.zero_grad(set_to_none=True)
        loss.float().backward()
        if not self.ddp:
            _hand_average_gradients(self.params, self.info.world_size)
        torch.nn.utils.clip_grad_norm_(self.params, 1.0, foreach=False)
        self.opt.step()
        self.times.append(time.perf_counter() - t0)


def worker(rank: int, args, init_file: str) -> None:
    from pvi_pipeline.training.distributed import DistInfo

    torch.set_num_threads(args.threads)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=args.world)
    info = DistInfo(rank, args.world, rank)
    hand, ddp = Variant(args, info, ddp=False), Variant(args, info, ddp=True)
    batches = make_batches(hand.policy.cfg, args.batch_size // args.world, rank, n=4)
    total = args.warmup + args.steps
    for i in range(total):
        batch, fixed = batches[i % len(batches)]
        order = (hand, ddp) if i % 2 == 0 else (ddp, hand)
        for v in order:
            v.step(batch, fixed, seed=10_000 * rank + i)

    # per step, the slowest rank's time (a data-parallel step ends when the last rank's does)
    rows = {}
    for name, v in (("hand all-reduce (old)", hand), ("DDP (trainer)", ddp)):
        t = torch.tensor(v.times[args.warmup :], dtype=torch.float64)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        rows[name] = [1e3 * x for x in t.tolist()]
    diff = max((a - b).abs().max().item() for a, b in zip(hand.params, ddp.params, strict=True))
    diff_t = torch.tensor([diff], dtype=torch.float64)
    dist.all_reduce(diff_t, op=dist.ReduceOp.MAX)
    if rank == 0:
        n_params = sum(p.numel() for p in hand.params)
        print(f"bench_ddp: torch {torch.__version__}, gloo, {args.world} ranks x {args.threads} thread(s), "
              f"{args.method} on the {args.preset} head ({n_params / 1e6:.2f} M trainable), global batch "
              f"{args.batch_size}, {args.steps} timed steps after {args.warmup} warm-up")  # fmt: skip
        print()
        print("| gradient average | median ms/step | mean ms/step | min ms/step |")
        print("|---|---:|---:|---:|")
        for name, ms in rows.items():
            print(f"| {name} | {statistics.median(ms):.2f} | {statistics.mean(ms):.2f} | {min(ms):.2f} |")
        hand_ms, ddp_ms = (statistics.median(ms) for ms in rows.values())
        print(f"\nDDP / hand (median): {ddp_ms / hand_ms:.3f}x")
        print(f"max |weight diff| between the two after {total} steps: {diff_t.item():.3g}")
    dist.destroy_process_group()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="tiny", help="tiny | wide | groot-n1.5 (action-head size)")
    p.add_argument("--method", default="pvi", help="base or an injection method (pvi, controlnet, ...)")
    p.add_argument("--batch-size", type=int, default=8, help="global batch, split over the ranks")
    p.add_argument("--steps", type=int, default=20, help="timed steps per variant")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    p.add_argument("--world", type=int, default=2, help="processes")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process")
    args = p.parse_args()
    if args.batch_size % args.world:
        p.error("--batch-size must divide by --world")
    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory(prefix="bench_ddp_") as tmp:
        mp.spawn(worker, args=(args, str(Path(tmp) / "rendezvous")), nprocs=args.world, join=True)


if __name__ == "__main__":
    main()
