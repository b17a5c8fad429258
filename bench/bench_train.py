"""Training from the feature cache: data-wait share, cache vs online-encoding speed, the paper-scale
FLOP model of the same ratio, and peak memory. Every number is measured in this one run.

    python bench/bench_train.py                       # small: 2 episodes x 30 frames, 12 steps
    python bench/bench_train.py --episodes 4 --length 60 --steps 40 --frames 8

1. data wait: `train_loop` (the trainer) on PVI over a real cache (vjepa2-tiny + vlm-tiny), at the
   `tiny` action-head preset and at a wider/deeper CPU preset; share of step time spent in
   `next(loader)` (goal <= 5 %).
2. cache vs online: the same PVI model, batches and train step, with the aux tokens and VLM
   embeddings recomputed per batch from the dataset's frames (episodes decoded, windows gathered,
   frozen vjepa2-tiny + vlm-tiny run) instead of read from the cache.
3. paper scale: FLOPs per sample of V-JEPA2 ViT-g (3 views x 8 frames, 384 px), the Eagle 2.5 VLM
   and a PVI training step on the groot-n1.5 head, counted from the configs (2 x weights x tokens
   for every matmul plus the attention terms); the counting rule is checked against torch's
   FlopCounterMode on the tiny configs, where a real step can run.
4. peak RSS (resource.getrusage) after each phase.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

WIDE = dict(  # the "larger CPU preset": tiny, 4x wider DiT, twice as deep, more future tokens
    hidden_size=256,
    input_embedding_dim=256,
    num_attention_heads=8,
    attention_head_dim=32,
    num_layers=8,
    num_target_vision_tokens=8,
)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


# ---- 1 + 2: measured -----------------------------------------------------------------------------


def build_cache(root: Path, episodes: int, length: int, image: tuple[int, int], frames: int) -> Path:
    from train_helpers import write_learnable_dataset

    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import run

    ds = write_learnable_dataset(root / "ds", episodes=episodes, length=length, image_size=image)
    job = ExtractJob(
        datasets=[str(ds)], out=str(root / "cache.zarr"), encoders=["vjepa2-tiny"], vlm="vlm-tiny",
        frames=frames, torch_threads=torch.get_num_threads(),
    )  # fmt: skip
    _, failed = run(job, progress=False)
    assert failed == 0
    return Path(job.out)


def make_pvi(head_overrides: dict, vlm_width: int, aux_dim: int, seed: int = 0):
    """PVI on a randomly initialized base head (speed does not depend on the base's values)."""
    from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead, make_method

    torch.manual_seed(seed)
    cfg = ActionHeadConfig.preset("tiny", backbone_embedding_dim=vlm_width, **head_overrides)
    head = FlowMatchingActionHead(cfg)
    policy = make_method("pvi", head, aux_dims={"vjepa2": aux_dim})
    return policy, policy.trainable_named_parameters()


class OnlineFeatures:
    """The cache loader's batches with aux tokens and VLM embeddings recomputed from the frames.

    Per batch: decode each episode the batch draws from (LeRobot video, every view), gather the
    windows, run the frozen encoder and VLM; state/action/masks stay the loader's. This is what a
    trainer without the cache does per step (GR00T's loader decodes per sample: more, not less).
    """

    def __init__(self, loader, dataset: Path, encoder, vlm, window, timings: dict):
        from pvi_pipeline.data.lerobot import open_dataset

        self.loader, self.dataset, self.encoder, self.vlm = loader, dataset, encoder, vlm
        self.window, self.timings = window, timings
        self.info = open_dataset(dataset)

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        from pvi_pipeline.cache.features import episode_views
        from pvi_pipeline.data.lerobot import load_episode
        from pvi_pipeline.data.windows import window_frame_indices
        from pvi_pipeline.schemas import keys

        batch = next(self.loader)
        t0 = time.perf_counter()
        episodes = {int(e): load_episode(self.info, int(e)) for e in batch[keys.B_EPISODE_INDEX].unique()}
        clips, current, texts = [], [], []
        for e, t in zip(
            batch[keys.B_EPISODE_INDEX].tolist(), batch[keys.B_FRAME_INDEX].tolist(), strict=True
        ):
            ep = episodes[e]
            frames = np.stack([ep.frames[v] for v in episode_views(ep)], axis=1)  # [T_ep, V, H, W, 3]
            idx = window_frame_indices(ep.timestamp, t, self.window)  # [T]
            clips.append(frames[idx].transpose(1, 0, 2, 3, 4))  # [V, T, H, W, 3]
            current.append(frames[t])  # [V, H, W, 3]
            texts.append(ep.task)
        t1 = time.perf_counter()
        aux = self.encoder.encode(torch.from_numpy(np.stack(clips)))  # [B, N, d_E]
        emb, mask = self.vlm.encode(torch.from_numpy(np.stack(current)), texts)  # [B, S, D], [B, S]
        t2 = time.perf_counter()
        self.timings["decode_s"] += t1 - t0
        self.timings["encode_s"] += t2 - t1
        self.timings["max_abs_diff"] = max(
            self.timings["max_abs_diff"], float((aux - batch[keys.B_AUX]["vjepa2"]).abs().max())
        )
        return {**batch, keys.B_AUX: {"vjepa2": aux}, keys.B_VL_EMBS: emb, keys.B_VL_MASK: mask}


def run_trainer(policy, trainable, loader, steps: int, batch_size: int, out: Path):
    """`steps` optimizer steps of the real training loop (its steps/s leaves out the final save)."""
    from pvi_pipeline.schemas.run import TrainConfig
    from pvi_pipeline.training.loop import train_loop

    cfg = TrainConfig(
        caches=["bench"], method="pvi", init="bench", out=str(out), steps=steps, batch_size=batch_size,
        checkpoint_every=10**9, log_every=10**9, warmup_ratio=0.0,
    )  # fmt: skip
    return train_loop(policy, trainable, loader, cfg, out, save_weights=lambda: {}, progress=False)


def measured(args, work: Path) -> dict:
    from pvi_pipeline.cache import CacheLoader, CacheStore
    from pvi_pipeline.data.windows import WindowSpec
    from pvi_pipeline.encoders import load_encoder, load_vlm

    t0 = time.perf_counter()
    cache = build_cache(work, args.episodes, args.length, tuple(args.image), args.frames)
    store = CacheStore.open(cache)
    n = store.manifest().num_rows
    print(f"cache: {n} samples, {args.episodes} episodes, {args.frames}-frame windows, "
          f"{args.image[0]}x{args.image[1]} images, built in {time.perf_counter() - t0:.1f} s; "
          f"peak RSS {peak_rss_mb():.0f} MB")  # fmt: skip
    vlm_width = int(store.features["vl_embs"][0][-1])
    aux_dim = int(store.features["vjepa2"][0][-1])

    def loader(seed=0, background=True):
        from pvi_pipeline.training.prefetch import BackgroundBatches

        ld = CacheLoader([cache], aux=["vjepa2"], batch_size=args.batch_size, seed=seed)
        return BackgroundBatches(ld) if background else ld  # as `train` streams it

    results = {}
    print(
        f"\n1. data wait of the trainer (PVI, batch {args.batch_size}, {args.steps} steps after {args.warmup} warm-up)"
    )
    for name, overrides, background in (
        ("tiny", {}, False),
        ("tiny", {}, True),
        ("tiny-wide", WIDE, True),
    ):
        policy, trainable = make_pvi(overrides, vlm_width, aux_dim)
        ld = loader(background=background)
        label = f"{name}, {'background batches' if background else 'plain CacheLoader'}"
        run_trainer(policy, trainable, ld, args.warmup, args.batch_size, work / f"warm-{name}")
        res = run_trainer(policy, trainable, ld, args.steps, args.batch_size, work / f"run-{name}")
        ld.close()
        params = sum(p.numel() for _, p in trainable)
        results[name] = res
        print(f"   {label:34s} {params / 1e6:6.2f} M trainable  {res.steps_per_s:6.2f} steps/s  "
              f"data wait {100 * res.data_wait_share:5.2f} % of step time  peak RSS {peak_rss_mb():.0f} MB")  # fmt: skip

    print("\n2. cache vs online encoding (tiny PVI, same batches, same encoders, same train step)")
    encoder = load_encoder(store.encoders["vjepa2"]["preset"])
    vlm = load_vlm(store.vlm["preset"])
    timings = {"decode_s": 0.0, "encode_s": 0.0, "max_abs_diff": 0.0}
    policy, trainable = make_pvi({}, vlm_width, aux_dim)
    base = loader(background=False)
    online = OnlineFeatures(
        iter(base), work / "ds", encoder, vlm, WindowSpec.from_dict(store.window), timings
    )
    run_trainer(policy, trainable, online, args.warmup, args.batch_size, work / "warm-online")
    timings.update(decode_s=0.0, encode_s=0.0)
    res = run_trainer(policy, trainable, online, args.steps, args.batch_size, work / "online")
    base.close()
    cached = 1 / results["tiny"].steps_per_s
    per_step = 1 / res.steps_per_s
    train_s = per_step * (1 - res.data_wait_share)
    print(f"   from the cache   {1 / cached:6.2f} steps/s")
    print(f"   online encoding  {1 / per_step:6.2f} steps/s  (per step: decode {1e3 * timings['decode_s'] / args.steps:.0f} ms, "
          f"encoders + VLM {1e3 * timings['encode_s'] / args.steps:.0f} ms, train {1e3 * train_s:.0f} ms)")  # fmt: skip
    print(f"   cache speed-up   {per_step / cached:6.2f}x   (online aux tokens vs cached: max |diff| "
          f"{timings['max_abs_diff']:.1e})   peak RSS {peak_rss_mb():.0f} MB")  # fmt: skip
    return {"tiny_speedup": per_step / cached}


# ---- 3: FLOP model ---------------------------------------------------------------------------------


def vit_flops(layers: int, width: int, ff: int, tokens: int, patch_in: int, ff_mats: int = 2) -> float:
    """Forward FLOPs of a ViT over `tokens`: qkv + out (4 d^2), MLP (ff_mats x d x ff), QK^T + AV
    (2 x 2 x N^2 x d), patch embedding (patch_in -> d)."""
    per_token = 4 * width * width + ff_mats * width * ff
    return layers * (2 * tokens * per_token + 4 * tokens * tokens * width) + 2 * tokens * patch_in * width


def vjepa2_flops(cfg: dict, views: int, frames: int) -> tuple[float, int]:
    """(forward FLOPs over all views, aux tokens per sample)."""
    crop, patch, tub = cfg["crop_size"], cfg["patch_size"], cfg["tubelet_size"]
    tokens = (frames // tub) * (crop // patch) ** 2
    ff = int(cfg["hidden_size"] * cfg["mlp_ratio"])
    one = vit_flops(cfg["num_hidden_layers"], cfg["hidden_size"], ff, tokens, 3 * tub * patch * patch)
    return views * one, views * tokens


def dinov2_flops(cfg: dict, views: int, crop: int) -> float:
    tokens = (crop // cfg["patch_size"]) ** 2 + 1  # + CLS
    d = cfg["hidden_size"]
    if cfg.get("use_swiglu_ffn"):  # DINOv2 SwiGLU: hidden = 2/3 x 4d rounded up to a multiple of 8
        ff, mats = (int(d * cfg["mlp_ratio"] * 2 / 3) + 7) // 8 * 8, 3
    else:
        ff, mats = int(d * cfg["mlp_ratio"]), 2
    return views * vit_flops(cfg["num_hidden_layers"], d, ff, tokens, 3 * cfg["patch_size"] ** 2, mats)


def vlm_flops(cfg: dict) -> float:
    """Eagle 2.5 as assembled here: SigLIP per view, Linear connector, first Qwen3 layers."""
    v, lang, views = cfg["vision"], cfg["language"], cfg["num_views"]
    img = (v["image_size"] // v["patch_size"]) ** 2
    vision = views * vit_flops(
        v["num_hidden_layers"], v["hidden_size"], v["intermediate_size"], img, 3 * v["patch_size"] ** 2
    )
    S, d = cfg["max_tokens"], lang["hidden_size"]
    q, kv = lang["num_attention_heads"] * lang["head_dim"], lang["num_key_value_heads"] * lang["head_dim"]
    per_token = d * q + 2 * d * kv + q * d + 3 * d * lang["intermediate_size"]  # SwiGLU MLP
    layers = cfg["select_layer"]
    language = layers * (2 * S * per_token + 4 * S * S * q)
    connector = 2 * views * img * v["hidden_size"] * d
    return vision + connector + language


def linear_flops(module: torch.nn.Module, prefix: str) -> dict[str, int]:
    """{linear name: in x out} for every nn.Linear under `module` (meta device ok)."""
    return {
        f"{prefix}{n}": m.in_features * m.out_features
        for n, m in module.named_modules()
        if isinstance(m, torch.nn.Linear)
    }


def pvi_step_flops(head_cfg, vl_tokens: int, aux_tokens: int, aux_dim: int) -> dict[str, float]:
    """FLOPs per sample of one PVI training step (forward + backward), by part.

    Counting rule: each Linear costs 2 x in x out per token it sees; attention 4 x N_q x N_kv x d.
    Backward: trainable layers 2x their forward (input and weight grads), frozen layers on the
    gradient path 1x (input grads only), frozen layers off it 0x (vlln + VL self-attention: their
    input is data; the main DiT's cross-attention K/V read those VL tokens).
    """
    from pvi_pipeline.models import FlowMatchingActionHead, make_method

    with torch.device("meta"):
        head = FlowMatchingActionHead(head_cfg)
        policy = make_method("pvi", head, aux_dims={"vjepa2": aux_dim})
    M = head_cfg.sequence_length  # state + future tokens + action tokens
    d = head_cfg.inner_dim
    cross = [i % 2 == 0 if head_cfg.interleave_self_attention else True for i in range(head_cfg.num_layers)]
    parts = {
        "vl_stack": 0.0,
        "main_dit": 0.0,
        "branch": 0.0,
        "aux_projector": 0.0,
        "injectors": 0.0,
        "head_io": 0.0,
    }

    def cross_kv(name: str) -> bool:
        """A cross-attention block's K/V projection (it reads the VL or aux tokens)."""
        if "transformer_blocks." not in name or not (".to_k" in name or ".to_v" in name):
            return False
        return cross[int(name.split("transformer_blocks.")[1].split(".")[0])]

    def tokens_of(name: str, kv_tokens: int) -> int:
        if cross_kv(name):
            return kv_tokens
        if "timestep_encoder" in name or "norm1.linear" in name or "proj_out_1" in name:
            return 1  # AdaLN / timestep MLP: once per sample
        return M

    for name, w in linear_flops(policy, "").items():
        if name.startswith("head.vl_self_attention"):
            parts["vl_stack"] += 2 * w * vl_tokens  # forward only
        elif name.startswith("head.model."):  # frozen; K/V of the VL tokens are off the grad path
            parts["main_dit"] += 2 * w * tokens_of(name, vl_tokens) * (1 if cross_kv(name) else 2)
        elif name.startswith("branch."):
            parts["branch"] += 3 * 2 * w * tokens_of(name, aux_tokens)
        elif name.startswith("aux_projector"):
            parts["aux_projector"] += 2 * 2 * w * aux_tokens  # forward + weight grads (input is data)
        elif name.startswith("injectors"):
            parts["injectors"] += 3 * 2 * w * M
        else:
            parts["head_io"] += 3 * 2 * w * M
    vl = head_cfg.vl_num_attention_heads * head_cfg.vl_attention_head_dim
    parts["vl_stack"] += head_cfg.vl_num_layers * 4 * vl_tokens * vl_tokens * vl
    for is_cross in cross:
        n_main, n_branch = (vl_tokens, aux_tokens) if is_cross else (M, M)
        parts["main_dit"] += 2 * 4 * M * n_main * d  # forward + grads of the queries' path
        parts["branch"] += 3 * 4 * M * n_branch * d
    # CategorySpecificLinear (state/action encoders, decoder) are not nn.Linear: per embodiment W
    for name, p in policy.named_parameters():
        if name.startswith("head.") and name.endswith(".W") and p.ndim == 3:
            parts["head_io"] += 3 * 2 * p.shape[1] * p.shape[2] * M
    return parts


def flop_counter_tiny(store_path: Path, batch_size: int) -> tuple[float, float]:
    """(FlopCounterMode FLOPs per sample of a real tiny PVI step, the rule's count for it)."""
    from torch.utils.flop_counter import FlopCounterMode

    from pvi_pipeline.cache import CacheLoader, CacheStore

    store = CacheStore.open(store_path)
    S, D = store.features["vl_embs"][0]
    L, dE = store.features["vjepa2"][0]
    policy, _ = make_pvi({}, int(D), int(dE))
    policy.train()
    ld = CacheLoader([store_path], aux=["vjepa2"], batch_size=batch_size, seed=0)
    batch = next(iter(ld))
    ld.close()
    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = policy.loss(batch)
        loss.backward()
    measured_flops = counter.get_total_flops() / batch_size
    rule = sum(pvi_step_flops(policy.head.cfg, int(S), int(L), int(dE)).values())
    return measured_flops, rule


def flop_model(cache: Path | None, batch_size: int) -> None:
    from pvi_pipeline.encoders.registry import spec_from_preset
    from pvi_pipeline.models import ActionHeadConfig

    vj = spec_from_preset("vjepa2-vitg-384").to_dict()["config"]
    dino = spec_from_preset("dinov2-giant").to_dict()
    vlm = spec_from_preset("vlm-groot-n1.5").to_dict()["config"]
    views, frames = 3, 8
    enc, aux_tokens = vjepa2_flops(vj, views, frames)
    dino_f = dinov2_flops(dino["config"], views, dino["preprocessing"]["crop"])
    vlm_f = vlm_flops(vlm)
    head_cfg = ActionHeadConfig.preset("groot-n1.5")
    parts = pvi_step_flops(head_cfg, vlm["max_tokens"], aux_tokens, vj["hidden_size"])
    step = sum(parts.values())
    T = 1e12
    print("\n3. paper scale, FLOPs per sample, counted from the configs (GPU-bound assumption: time ~ FLOPs)")
    print(
        f"   V-JEPA2 ViT-g, {views} views x {frames} frames at {vj['crop_size']} px ({aux_tokens} tokens): {enc / T:6.2f} TFLOP"
    )
    print(
        f"   (DINOv2-giant, last frame, {views} views at {dino['preprocessing']['crop']} px:        {dino_f / T:6.2f} TFLOP)"
    )
    print(
        f"   VLM (Eagle 2.5: SigLIP x {views} + {vlm['select_layer']} Qwen3 layers over {vlm['max_tokens']} tokens):          {vlm_f / T:6.2f} TFLOP"
    )
    print(f"   PVI training step on groot-n1.5 (fwd + bwd):                        {step / T:6.2f} TFLOP")
    print("      " + ", ".join(f"{k} {v / T:.2f}" for k, v in parts.items()))
    online = enc + vlm_f + step
    print(f"   online (encoders + VLM + step) / cached (step): {online / step:5.2f}x  "
          f"(frozen encoders are {100 * (enc + vlm_f) / online:.0f} % of the online FLOPs)")  # fmt: skip
    if cache is not None:
        measured_flops, rule = flop_counter_tiny(cache, batch_size)
        print(f"   check of the rule on the tiny PVI step: FlopCounterMode {measured_flops / 1e6:.1f} MFLOP/sample, "
              f"rule {rule / 1e6:.1f} MFLOP/sample ({rule / measured_flops:.2f}x)")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--length", type=int, default=30, help="frames per episode")
    p.add_argument("--image", type=int, nargs=2, default=(48, 64), metavar=("H", "W"))
    p.add_argument("--frames", type=int, default=8, help="window length T (paper: 8)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=12, help="timed steps per setting")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    p.add_argument("--threads", type=int, default=1, help="torch threads (the box is shared)")
    p.add_argument("--flops-only", action="store_true", help="only the paper-scale FLOP model")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"bench_train: torch {torch.__version__}, {args.threads} thread(s)")
    if args.flops_only:
        flop_model(None, args.batch_size)
        return
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        work = Path(tmp)
        measured(args, work)
        flop_model(work / "cache.zarr", args.batch_size)
        torch.set_num_threads(args.threads)
    print(f"\n4. peak RSS of the whole run: {peak_rss_mb():.0f} MB")


if __name__ == "__main__":
    main()
