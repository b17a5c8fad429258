"""Time one training step (loss + backward + AdamW) and one 4-step sample per injection method.

    python bench/bench_models.py                       # tiny preset on CPU, batch 8
    python bench/bench_models.py --preset groot-n1.5 --device cuda --batch 32 --bf16

Ratios are measured in one run against the `none` baseline on the same machine. Aux tokens are
random [B, N, d_E] (V-JEPA2 ViT-g/384, 3 views x 8 frames: N = 3 * 4 * 576 = 6912 at full size).
"""

from __future__ import annotations

import argparse
import time

import torch

from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead, list_methods, make_method


def make_batch(
    cfg: ActionHeadConfig, batch: int, vl_tokens: int, aux_tokens: int, aux_dim: int, device: str
) -> dict:
    g = torch.Generator().manual_seed(0)
    b = {
        "state": torch.randn(batch, cfg.state_dim, generator=g),
        "action": torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g),
        "action_mask": torch.ones(batch, cfg.action_horizon, dtype=torch.bool),
        "vl_embs": torch.randn(batch, vl_tokens, cfg.backbone_embedding_dim, generator=g),
        "aux": {"vjepa2": torch.randn(batch, aux_tokens, aux_dim, generator=g)},
    }
    return {
        k: ({n: t.to(device) for n, t in v.items()} if isinstance(v, dict) else v.to(device))
        for k, v in b.items()
    }


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--vl-tokens", type=int, default=64)
    parser.add_argument("--aux-tokens", type=int, default=96)
    parser.add_argument("--aux-dim", type=int, default=1408)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast")
    parser.add_argument("--checkpointing", action="store_true", help="gradient checkpointing on the DiTs")
    parser.add_argument("--methods", default=",".join(list_methods()))
    args = parser.parse_args()
    torch.set_num_threads(1) if args.device == "cpu" else None
    torch.manual_seed(0)
    cfg = ActionHeadConfig.preset(args.preset)
    batch = make_batch(cfg, args.batch, args.vl_tokens, args.aux_tokens, args.aux_dim, args.device)
    dtype = torch.bfloat16 if args.bf16 else torch.float32
    results = {}
    for method in args.methods.split(","):
        with torch.device(args.device):
            head = FlowMatchingActionHead(cfg)
        policy = make_method(
            method, head, {"vjepa2": args.aux_dim}, gradient_checkpointing=args.checkpointing
        ).train()
        opt = torch.optim.AdamW([p for _, p in policy.trainable_named_parameters()], lr=1e-4)
        if args.device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        times = []
        for _ in range(args.steps + 1):  # first step is warm-up
            sync(args.device)
            t0 = time.perf_counter()
            with torch.autocast(args.device.split(":")[0], dtype=dtype, enabled=args.bf16):
                loss = policy.loss(batch)[0]
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
            sync(args.device)
            times.append(time.perf_counter() - t0)
        policy.eval()
        sync(args.device)
        t0 = time.perf_counter()
        with torch.autocast(args.device.split(":")[0], dtype=dtype, enabled=args.bf16):
            policy.sample(batch, steps=4)
        sync(args.device)
        sample_s = time.perf_counter() - t0
        peak = torch.cuda.max_memory_allocated() / 2**30 if args.device.startswith("cuda") else float("nan")
        step = sum(times[1:]) / len(times[1:])
        results[method] = step
        trainable = sum(p.numel() for _, p in policy.trainable_named_parameters())
        print(
            f"{method:13s} step {step * 1e3:8.1f} ms  sample(4) {sample_s * 1e3:8.1f} ms  "
            f"trainable {trainable / 1e6:8.2f} M  peak {peak:6.2f} GiB  loss {loss.item():.4f}",
            flush=True,
        )
        del policy, head, opt
        if args.device.startswith("cuda"):
            torch.cuda.empty_cache()
    if "none" in results:
        print(
            "step time relative to none: "
            + ", ".join(f"{m} {t / results['none']:.2f}x" for m, t in results.items())
        )


if __name__ == "__main__":
    main()
