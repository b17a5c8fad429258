"""The paper-size path on one GPU (issue #34): encoders, training step, serving and correctness,
measured in one run of one command, written to one JSON + one markdown table.

    PYTHONPATH=. python bench/gpu_check.py --out OUT                 # CUDA: paper presets, bf16
    PYTHONPATH=. python bench/gpu_check.py --out OUT --quick         # fewer samples/steps/plans
    python bench/gpu_check.py --out OUT --device cpu --scale tiny    # CPU: tiny presets (the test)

Sections (each under its own timeout and the whole run's --budget-s; a section that runs out
of time or fails is recorded as such and the next one runs):
1. encoders: windows/s and peak memory of vjepa2-vitg-384 (3 views x 8 frames), dinov2-giant and
   vlm-groot-n1.5 at two batch sizes, from uint8 frames at the paper's raw 480 x 640. Weights are
   random, built from the real configs on the device and saved as checkpoint folders under the
   work dir ($PVI_CHECKPOINT_DIR points there), then loaded by `load_encoder` / `load_vlm`.
2. train: `training.session.train` (the `train` command's code) on synthetic caches of the real
   shapes on local disk: a 1-step groot-n1.5 `base` run, then `none` and `pvi` fine-tunes from it,
   `pvi` from the bf16 layout and from the int8 layout (`extract --storage int8`: codes cross to
   the GPU and are dequantized there). Samples/s and data-wait share from metrics.jsonl (log
   every step, warm-up steps left out), peak memory, MFU = FLOP-model count / GPU bf16 peak.
3. online: the same PVI step timed with the window encoded online (V-JEPA2 + VLM on random frames)
   and from the cache, in one hand loop (same policy, batch, optimizer): the cache's speed-up,
   beside the FLOP model's 7.6x prediction.
4. serve: p50/p99 latency of one plan of the pvi run (encoders + VLM + action head) in-process
   (`RunPolicy`) and through `pvi-pipeline serve` (its own process, websocket client here).
5. correctness: tiny presets on the device against CPU (encoders, VLM, PVI loss and sampled
   actions; fp32 and bf16 tolerances stated in the output), and a 20-step tiny PVI training
   stopped at step 10 and resumed, against the uninterrupted run on the same device.

Imports only torch, transformers and the project (zarr, pydantic, websockets, msgpack beside
them); no simulation or video. The FLOP model is bench_train's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

# Dense bf16 tensor-core peak (no sparsity), TFLOP/s, by a substring of the device name.
BF16_PEAK_TFLOPS = [
    ("H200", 989.4),
    ("H100 PCIe", 756.0),
    ("H100", 989.4),  # SXM / HBM3
    ("GH200", 989.4),
    ("A100", 312.0),
    ("L40S", 362.1),
    ("L4", 121.0),
    ("A10", 125.0),
]

PAPER = {"vjepa2": "vjepa2-vitg-384", "dinov2": "dinov2-giant", "vlm": "vlm-groot-n1.5", "head": "groot-n1.5"}
TINY = {"vjepa2": "vjepa2-tiny", "dinov2": "dinov2-tiny", "vlm": "vlm-tiny", "head": "tiny"}
VIEWS, FRAMES = 3, 8
WINDOW = {"num_frames": FRAMES, "sample_fps": 4.0, "action_horizon": 16}
INSTRUCTION = "transfer the cube to the other arm"

# What "equal" means for the device-vs-CPU forward: max |device - cpu| <= tol x max |cpu|.
# fp32: cuDNN/cuBLAS may use TF32 for convolutions (PyTorch's default) and reorder sums;
# bf16: autocast on the device (8-bit mantissa) against fp32 on the CPU.
TOL = {"float32": 5e-3, "bfloat16": 5e-2}


# ---- plumbing ------------------------------------------------------------------------------------


class SectionTimeout(Exception):
    pass


@contextlib.contextmanager
def alarm(seconds: float):
    """SIGALRM after `seconds` raises SectionTimeout in the main thread (Unix)."""
    if seconds <= 0:
        raise SectionTimeout("no time left in the budget")

    def handler(signum, frame):
        raise SectionTimeout(f"ran past its {seconds:.0f} s")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None


def device_info(device: torch.device, peak_override: float | None) -> dict:
    info = {"device": str(device), "torch": torch.__version__, "cuda": torch.version.cuda}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        name = props.name
        info.update(
            name=name, memory_gib=round(props.total_memory / 2**30, 1), sms=props.multi_processor_count
        )
    else:
        import platform

        name = platform.processor() or platform.machine()
        info.update(name=f"CPU ({name}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads)")
    peak = peak_override
    if peak is None and device.type == "cuda":
        peak = next((p for key, p in BF16_PEAK_TFLOPS if key in name), None)
    info["bf16_peak_tflops"] = peak
    return info


def timed(fn, device: torch.device, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        fn()
        sync(device)
        out.append(time.perf_counter() - t0)
    return out


def pct_ms(values: list[float]) -> dict:
    a = np.asarray(values) * 1e3
    return {"n": len(a), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


# ---- random checkpoints of the paper presets -------------------------------------------------------


def write_random_checkpoints(
    root: Path, names: list[str], device: torch.device, configs: dict[str, dict] | None = None
) -> dict[str, float]:
    """Random weights from each preset's real config, built on `device` in bf16 and saved in the
    folder layout `load_encoder` / `load_vlm` read ($PVI_CHECKPOINT_DIR/<preset>). {name: seconds}.
    configs: {name: config} instead of the preset's (the CPU test writes small ones)."""
    from transformers import (
        Dinov2Config,
        Dinov2Model,
        Qwen3Model,
        SiglipVisionModel,
        VJEPA2Config,
        VJEPA2Model,
    )

    from pvi_pipeline.encoders import presets as P
    from pvi_pipeline.encoders import vlm as V

    times = {}
    for name in names:
        folder = root / name
        if (folder / "config.json").is_file():
            continue
        t0 = time.perf_counter()
        torch.manual_seed(0)
        with torch.device(device), P.quiet_transformers():
            cfg = (configs or {}).get(name) or (P.PRESETS[name].config if name in P.PRESETS else None)
            if cfg is not None and cfg["model_type"] != V.MODEL_TYPE:
                cfg = dict(cfg)
                if cfg["model_type"] == "vjepa2":
                    model = VJEPA2Model(VJEPA2Config.from_dict(cfg))
                else:
                    model = Dinov2Model(Dinov2Config.from_dict(cfg))
                model.to(torch.bfloat16).save_pretrained(folder)
            else:
                config = json.loads(json.dumps(cfg or V.VLM_PRESETS[name][0]))
                tokenizer = V.build_word_tokenizer(
                    config["num_views"]
                )  # the compute needs no real vocabulary
                config["language"]["pad_token_id"] = tokenizer.pad_token_id
                vision_cfg, language_cfg = V._sub_configs(config, int(config["select_layer"]))
                backbone = V.EagleBackbone(
                    SiglipVisionModel(vision_cfg),
                    Qwen3Model(language_cfg),
                    tokenizer.convert_tokens_to_ids(V.IMG_CONTEXT),
                ).to(torch.bfloat16)
                V.save_vlm(backbone, tokenizer, config, folder)
        times[name] = time.perf_counter() - t0
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return times


# ---- 1. encoders ---------------------------------------------------------------------------------


def section_encoders(ctx) -> dict:
    from pvi_pipeline.encoders import load_encoder, load_vlm

    a, dev, names = ctx.args, ctx.device, ctx.names
    h, w = ctx.image
    rows = []
    batches = a.enc_batches or ([2, 8] if ctx.paper else [1, 2])
    vlm_batches = a.vlm_batches or ([8, 32] if ctx.paper else [1, 2])
    g = torch.Generator().manual_seed(0)
    for key in ("vjepa2", "dinov2", "vlm"):
        name = names[key]
        ctx.check_time()
        t0 = time.perf_counter()
        model = load_vlm(name, device=dev) if key == "vlm" else load_encoder(name, device=dev)
        load_s = time.perf_counter() - t0
        for b in vlm_batches if key == "vlm" else batches:
            ctx.check_time()
            if key == "vlm":
                x = torch.randint(0, 256, (b, VIEWS, h, w, 3), generator=g, dtype=torch.uint8)
                fn = lambda m=model, x=x, b=b: m.encode(x, [INSTRUCTION] * b)  # noqa: E731
                out_shape = [b, model.max_tokens, model.width]
            else:
                x = torch.randint(0, 256, (b, VIEWS, FRAMES, h, w, 3), generator=g, dtype=torch.uint8)
                fn = lambda m=model, x=x: m.encode(x)  # noqa: E731
                out_shape = [b, model.tokens(FRAMES, VIEWS), model.width]
            reset_peak(dev)
            try:
                timed(fn, dev, 1)  # warm-up (kernel selection)
                times = timed(fn, dev, a.repeats)
            except torch.OutOfMemoryError as err:
                rows.append({"encoder": name, "batch": b, "status": f"out of memory ({str(err)[:80]})"})
                continue
            s = float(np.median(times))
            rows.append({
                "encoder": name, "batch": b, "dtype": str(model.input_dtype).removeprefix("torch."),
                "input": f"uint8 {VIEWS} views x {1 if key != 'vjepa2' else FRAMES} frames {h}x{w}",
                "out": out_shape, "ms_per_call": 1e3 * s, "windows_per_s": b / s,
                "peak_gib": peak_gib(dev), "load_s": load_s, "repeats": a.repeats,
                "predicted_tflop_per_window": ctx.flops.get(key),
            })  # fmt: skip
            print(
                f"  {name:16s} batch {b:3d}: {b / s:8.2f} windows/s  peak {rows[-1]['peak_gib']} GiB",
                flush=True,
            )
        del model
        reset_peak(dev)
    return {"rows": rows}


# ---- 2. training from the cache -----------------------------------------------------------------


def make_cache(
    path: Path, ctx, storage: str = "", episodes: int | None = None, length: int | None = None
) -> Path:
    """A complete store of the real feature shapes (random values), with the encoder and VLM
    records of the checkpoints this run uses, so a run trained on it can be served."""
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.cache.synthetic import synthetic_arrays, synthetic_layout, synthetic_units
    from pvi_pipeline.encoders import checkpoint_spec
    from pvi_pipeline.schemas.keys import ACTION_DIM, STATE_DIM

    if path.exists():
        return path
    enc = checkpoint_spec(ctx.names["vjepa2"]).to_dict()
    vlm = checkpoint_spec(ctx.names["vlm"]).to_dict()
    n_tok = ctx.spec["vjepa2"].tokens(FRAMES, VIEWS)
    aux = {"vjepa2": ((n_tok, enc["width"]), enc["out_dtype"])}
    episodes = episodes or ctx.episodes
    layout = synthetic_layout(
        aux=aux,
        vlm=((vlm["max_tokens"], vlm["width"]), vlm["out_dtype"]),
        num_episodes=episodes,
        storage=storage,
    )
    layout = layout.model_copy(update={"encoders": {"vjepa2": enc}, "vlm": vlm, "window": dict(WINDOW)})
    units = synthetic_units(episodes, [length or ctx.episode_length] * episodes)
    stats = {
        "state": {"min": [-2.0] * STATE_DIM, "max": [2.0] * STATE_DIM},
        "action": {"min": [-2.0] * ACTION_DIM, "max": [2.0] * ACTION_DIM},
    }
    store = CacheStore.create(path, layout, stats, units)
    for u in units:
        store.write_unit(u, synthetic_arrays(layout, u, seed=0))
    store.rebuild_manifest()
    return path


def du_gib(path: Path) -> float:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**30


def train_run(ctx, cache: Path, method: str, out: Path, steps: int, init: str | None = None, **kw):
    from pvi_pipeline.schemas.run import TrainConfig
    from pvi_pipeline.training.metrics import read_metrics
    from pvi_pipeline.training.session import train

    cfg = TrainConfig(
        caches=[str(cache)], method=method, out=str(out), preset=ctx.names["head"], init=init,
        steps=steps, batch_size=ctx.train_batch, checkpoint_every=10**6, log_every=1, warmup_ratio=0.0,
        **kw,
    )  # fmt: skip
    reset_peak(ctx.device)
    res = train(cfg, device=str(ctx.device), progress=False)
    rows = [r for r in read_metrics(out) if "loss" in r]
    return res, rows


def section_train(ctx) -> dict:
    from bench_train import pvi_step_flops

    from pvi_pipeline.models import ActionHeadConfig

    a, work = ctx.args, ctx.work
    rows, caches = [], {}
    for storage in ("", "int8"):
        ctx.check_time()
        t0 = time.perf_counter()
        caches[storage] = make_cache(work / f"cache-{storage or 'bf16'}.zarr", ctx, storage)
        print(
            f"  cache {storage or 'bf16'}: {du_gib(caches[storage]):.2f} GiB in {time.perf_counter() - t0:.1f} s",
            flush=True,
        )
    ctx.check_time()
    base_dir = work / "run-base"
    if not base_dir.exists():
        train_run(ctx, caches[""], "base", base_dir, steps=1)
    ctx.base_dir = base_dir
    head_cfg = ActionHeadConfig.preset(ctx.names["head"], backbone_embedding_dim=ctx.spec["vlm"].width)
    vl_tokens = ctx.spec["vlm"].max_tokens
    aux_tokens = ctx.spec["vjepa2"].tokens(FRAMES, VIEWS)
    model_flops = {
        "pvi": sum(pvi_step_flops(head_cfg, vl_tokens, aux_tokens, ctx.spec["vjepa2"].width).values()),
        "none": sum(none_step_flops(head_cfg, vl_tokens).values()),
    }
    steps = a.warmup + a.steps
    for method, storage in (("none", ""), ("pvi", ""), ("pvi", "int8")):
        ctx.check_time()
        label = f"{method}, {storage or 'bf16'} cache"
        out = work / f"run-{method}-{storage or 'bf16'}"
        try:
            res, metrics = train_run(ctx, caches[storage], method, out, steps, init=str(base_dir))
        except torch.OutOfMemoryError as err:
            rows.append({"run": label, "status": f"out of memory ({str(err)[:80]})"})
            continue
        timed_rows = metrics[a.warmup :]
        step_s = [1 / r["steps_per_s"] for r in timed_rows]
        s = float(np.median(step_s))
        wait = float(np.mean([r["data_wait"] for r in timed_rows]))
        flops = model_flops[method]
        achieved = flops * ctx.train_batch / s
        peak = ctx.info.get("bf16_peak_tflops")
        rows.append({
            "run": label, "method": method, "storage": storage or "bf16", "batch": ctx.train_batch,
            "steps_timed": len(timed_rows), "ms_per_step": 1e3 * s, "samples_per_s": ctx.train_batch / s,
            "data_wait_share": wait, "peak_gib": peak_gib(ctx.device),
            "flop_model_tflop_per_sample": flops / 1e12, "achieved_tflops": achieved / 1e12,
            "mfu": achieved / (peak * 1e12) if peak else None, "final_loss": res.last_loss,
        })  # fmt: skip
        if method == "pvi" and not storage:
            ctx.pvi_run = out
        r = rows[-1]
        print(f"  {label:20s}: {r['samples_per_s']:8.2f} samples/s, data wait {100 * wait:5.1f} %, "
              f"peak {r['peak_gib']} GiB, MFU {r['mfu']}", flush=True)  # fmt: skip
    return {"rows": rows, "cache_gib": {k or "bf16": du_gib(v) for k, v in caches.items()}}


def none_step_flops(head_cfg, vl_tokens: int) -> dict[str, float]:
    """FLOPs per sample of one `none` step (the whole head trains), by bench_train's counting rule:
    every Linear 2 x in x out per token it sees, attention 4 x N_q x N_kv x d, backward 2x the
    forward for every trainable layer (3x in all; the first layer's input grads are counted too)."""
    from bench_train import linear_flops

    from pvi_pipeline.models import FlowMatchingActionHead

    with torch.device("meta"):
        head = FlowMatchingActionHead(head_cfg)
    M, d = head_cfg.sequence_length, head_cfg.inner_dim
    cross = [i % 2 == 0 if head_cfg.interleave_self_attention else True for i in range(head_cfg.num_layers)]
    parts = {"vl_stack": 0.0, "main_dit": 0.0, "head_io": 0.0}
    for name, w in linear_flops(head, "").items():
        if name.startswith("vl_self_attention"):
            parts["vl_stack"] += 3 * 2 * w * vl_tokens
        elif name.startswith("model."):
            tokens = M
            if "transformer_blocks." in name and (".to_k" in name or ".to_v" in name):
                if cross[int(name.split("transformer_blocks.")[1].split(".")[0])]:
                    tokens = vl_tokens
            if "timestep_encoder" in name or "norm1.linear" in name or "proj_out_1" in name:
                tokens = 1
            parts["main_dit"] += 3 * 2 * w * tokens
        else:
            parts["head_io"] += 3 * 2 * w * M
    vl = head_cfg.vl_num_attention_heads * head_cfg.vl_attention_head_dim
    parts["vl_stack"] += 3 * head_cfg.vl_num_layers * 4 * vl_tokens * vl_tokens * vl
    for is_cross in cross:
        parts["main_dit"] += 3 * 4 * M * (vl_tokens if is_cross else M) * d
    for name, p in head.named_parameters():
        if name.endswith(".W") and p.ndim == 3:
            parts["head_io"] += 3 * 2 * p.shape[1] * p.shape[2] * M
    return parts


# ---- 3. online encoding vs the cache --------------------------------------------------------------


def section_online(ctx) -> dict:
    from pvi_pipeline.cache import CacheLoader
    from pvi_pipeline.encoders import load_encoder, load_vlm
    from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead, make_method
    from pvi_pipeline.schemas import keys
    from pvi_pipeline.training.loop import to_device

    a, dev, b = ctx.args, ctx.device, ctx.train_batch
    cache = ctx.work / "cache-bf16.zarr"
    if not cache.exists():
        make_cache(cache, ctx)
    h, w = ctx.image
    enc = load_encoder(ctx.names["vjepa2"], device=dev)
    vlm = load_vlm(ctx.names["vlm"], device=dev)
    torch.manual_seed(0)
    cfg = ActionHeadConfig.preset(ctx.names["head"], backbone_embedding_dim=vlm.width)
    with torch.device(dev):
        head = FlowMatchingActionHead(cfg)
    policy = make_method("pvi", head, aux_dims={"vjepa2": enc.width}).to(dev).train()
    trainable = [p for _, p in policy.trainable_named_parameters()]
    opt = torch.optim.AdamW(trainable, lr=1e-4, fused=dev.type == "cuda")
    loader = CacheLoader([cache], aux=["vjepa2"], batch_size=b, seed=0, dequantize=True)
    batches = iter(loader)
    g = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 256, (b, VIEWS, FRAMES, h, w, 3), generator=g, dtype=torch.uint8)
    bf16 = dev.type == "cuda"

    def step(online: bool):
        batch = to_device(next(batches), dev)
        if online:
            batch[keys.B_AUX] = {"vjepa2": enc.encode(frames)}
            batch[keys.B_VL_EMBS], batch[keys.B_VL_MASK] = vlm.encode(frames[:, :, -1], [INSTRUCTION] * b)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
            loss, _ = policy.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.float().backward()
        opt.step()

    res = {}
    reset_peak(dev)
    for mode in ("cached", "online"):
        ctx.check_time()
        timed(lambda m=mode: step(m == "online"), dev, 1)
        res[mode] = float(np.median(timed(lambda m=mode: step(m == "online"), dev, a.online_steps)))
    loader.close()
    speedup = res["online"] / res["cached"]
    print(
        f"  cached {1e3 * res['cached']:.1f} ms/step, online {1e3 * res['online']:.1f} ms/step: {speedup:.2f}x",
        flush=True,
    )
    return {
        "batch": b, "steps_timed": a.online_steps, "cached_ms_per_step": 1e3 * res["cached"],
        "online_ms_per_step": 1e3 * res["online"], "speedup": speedup, "peak_gib": peak_gib(dev),
        "predicted_speedup": ctx.flops.get("online_over_cached"),
        "note": "cached: batch from the cache (bf16, read + moved each step); online: the same batch with "
                "aux tokens and VL embeddings from V-JEPA2 + VLM on random uint8 frames (decode not counted)",
    }  # fmt: skip


# ---- 4. serving -----------------------------------------------------------------------------------


class _Env:
    fps = 50.0
    instruction = INSTRUCTION


def _obs(views, h, w, rng, state_dim=14) -> dict:
    images = {v: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for v in views}
    return {
        "images": images,
        "state": rng.uniform(-1, 1, state_dim).astype(np.float32),
        "instruction": INSTRUCTION,
    }


def start_server(run: Path, device: str, timeout_s: float) -> tuple[subprocess.Popen, str]:
    """`python -m pvi_pipeline serve --port 0` in its own process; (process, URL) once it listens."""
    cmd = [
        sys.executable,
        "-m",
        "pvi_pipeline",
        "serve",
        "--run",
        str(run),
        "--port",
        "0",
        "--device",
        device,
    ]
    cmd += ["--action-steps", "1", "--temporal-ensemble", "off"]  # every act plans
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env = {
        **os.environ,
        "PYTHONPATH": path,
        "PYTHONUNBUFFERED": "1",
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1"),
    }
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT
    )
    deadline = time.monotonic() + timeout_s
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("serving "):
            return proc, line.split(" on ")[-1].strip()
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise RuntimeError(f"pvi-pipeline serve did not start: {''.join(lines[-8:])}")


def section_serve(ctx) -> dict:
    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.schemas.keys import VIEWS as VIEW_NAMES
    from pvi_pipeline.serve.client import PolicyClient

    a, dev = ctx.args, ctx.device
    run = getattr(ctx, "pvi_run", None)
    if run is None:
        raise RuntimeError("no pvi run (the train section did not produce one)")
    h, w = ctx.image
    plans = a.warmup_plans + a.plans
    rng = np.random.default_rng(0)
    local = RunPolicy.from_run(run, action_steps=1, device=str(dev))
    local.reset(_Env(), None, seed=0)
    for _ in range(plans):
        ctx.check_time()
        local.act(_obs(VIEW_NAMES, h, w, rng))
    split = {k: 1e3 * local.last_timing[k] for k in ("encoders_s", "vlm_s", "action_head_s")}
    in_process = pct_ms(local.plan_s[a.warmup_plans :])
    del local
    reset_peak(dev)
    print(
        f"  in-process plan: p50 {in_process['p50_ms']:.1f} ms, p99 {in_process['p99_ms']:.1f} ms", flush=True
    )

    ctx.check_time()
    proc, url = start_server(run, str(dev), timeout_s=max(30.0, ctx.remaining() - 10))
    rtt, server = [], []
    try:
        with PolicyClient(url, timeout_s=120.0) as client:
            client.reset(seed=0, instruction=INSTRUCTION, fps=50.0, action_steps=1, temporal_ensemble="off")
            for i in range(plans):
                ctx.check_time()
                obs = _obs(client.metadata["views"], h, w, rng, int(client.metadata["state_dim"]))
                obs.pop("instruction")
                t0 = time.perf_counter()
                reply = client.act(obs)
                if i >= a.warmup_plans and reply["planned"]:
                    rtt.append(time.perf_counter() - t0)
                    server.append(reply["timing"])
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    served = pct_ms(rtt)
    parts = {
        k: pct_ms([t[k] for t in server])
        for k in ("encoders_s", "vlm_s", "action_head_s")
        if server and k in server[0]
    }
    print(f"  through serve:   p50 {served['p50_ms']:.1f} ms, p99 {served['p99_ms']:.1f} ms", flush=True)
    return {
        "frames": f"{VIEWS} views {h}x{w}, {FRAMES}-frame windows at 4 fps, 4 Euler steps, action_steps 1",
        "in_process": in_process, "serve": served, "serve_split": parts,
        "in_process_last_split_ms": split,
    }  # fmt: skip


# ---- 5. correctness -------------------------------------------------------------------------------


def _rel(x: torch.Tensor, ref: torch.Tensor) -> float:
    x, ref = x.detach().float().cpu(), ref.detach().float().cpu()
    return float((x - ref).abs().max() / ref.abs().max().clamp_min(1e-12))


def section_correctness(ctx) -> dict:
    from pvi_pipeline.encoders import load_encoder, load_vlm
    from pvi_pipeline.models import ActionHeadConfig, FlowMatchingActionHead, make_method

    dev, cpu = ctx.device, torch.device("cpu")
    other = dev if dev.type == "cuda" else cpu
    note = "" if dev.type == "cuda" else "no CUDA: the CPU against itself (code path only)"
    h, w = 48, 64
    g = torch.Generator().manual_seed(0)
    clips = torch.randint(0, 256, (2, VIEWS, FRAMES, h, w, 3), generator=g, dtype=torch.uint8)
    rows = []

    def add(what, dtype, rel):
        rows.append(
            {"what": what, "dtype": dtype, "max_rel_diff": rel, "tol": TOL[dtype], "ok": rel <= TOL[dtype]}
        )

    for name in ("vjepa2-tiny", "dinov2-tiny"):
        ref = load_encoder(name, device=cpu).encode(clips)
        enc = load_encoder(name, device=other)
        add(name, "float32", _rel(enc.encode(clips), ref))
        with torch.autocast(other.type, dtype=torch.bfloat16, enabled=other.type == "cuda"):
            add(name, "bfloat16", _rel(enc.encode(clips), ref))
    ref_vlm, _ = load_vlm("vlm-tiny", device=cpu).encode(clips[:, :, -1], [INSTRUCTION] * 2)
    vlm = load_vlm("vlm-tiny", device=other)
    add("vlm-tiny", "float32", _rel(vlm.encode(clips[:, :, -1], [INSTRUCTION] * 2)[0], ref_vlm))
    with torch.autocast(other.type, dtype=torch.bfloat16, enabled=other.type == "cuda"):
        add("vlm-tiny", "bfloat16", _rel(vlm.encode(clips[:, :, -1], [INSTRUCTION] * 2)[0], ref_vlm))

    # the tiny PVI head: loss and sampled actions with the same weights, noise and times
    torch.manual_seed(0)
    cfg = ActionHeadConfig.preset("tiny", backbone_embedding_dim=64)
    policy = make_method("pvi", FlowMatchingActionHead(cfg), aux_dims={"vjepa2": 64}).eval()
    from bench_models import make_batch

    batch = make_batch(cfg, 4, 96, 192, 64, "cpu")
    noise = torch.randn(4, cfg.action_horizon, cfg.max_action_dim, generator=g)
    t = torch.rand(4, generator=g)
    with torch.no_grad():
        ref_loss = policy.loss(batch, noise=noise, t=t)[0]
        ref_act = policy.sample(batch, steps=4, noise=noise)
        moved = {
            k: ({n: x.to(other) for n, x in v.items()} if isinstance(v, dict) else v.to(other))
            for k, v in batch.items()
        }
        p2 = policy.to(other)
        for dtype in ("float32", "bfloat16"):
            with torch.autocast(
                other.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16" and other.type == "cuda"
            ):
                add(
                    "pvi tiny loss",
                    dtype,
                    _rel(p2.loss(moved, noise=noise.to(other), t=t.to(other))[0], ref_loss),
                )
                add(
                    "pvi tiny sample(4)",
                    dtype,
                    _rel(p2.sample(moved, steps=4, noise=noise.to(other)), ref_act),
                )

    resume = kill_resume(ctx)
    ok = all(r["ok"] for r in rows) and resume["equal"]
    return {"note": note, "forward": rows, "resume": resume, "ok": ok}


def kill_resume(ctx) -> dict:
    """20 tiny PVI steps on the device, stopped after 10 (checkpoint, new process state) and
    resumed, against the uninterrupted 20: loss curves and final weights must be identical."""
    from safetensors.torch import load_file

    from pvi_pipeline.schemas.run import TrainConfig
    from pvi_pipeline.training.checkpoint import last_checkpoint
    from pvi_pipeline.training.metrics import read_metrics
    from pvi_pipeline.training.session import train

    work = ctx.work / "resume"
    tiny = Ctx.tiny_view(ctx)
    cache = make_cache(work / "cache.zarr", tiny, episodes=2, length=12)
    dev = str(ctx.device)

    def cfg(method, out, steps, init=None):
        return TrainConfig(caches=[str(cache)], method=method, out=str(out), preset="tiny", init=init, steps=steps,
                           batch_size=4, checkpoint_every=5, log_every=1, warmup_ratio=0.1)  # fmt: skip

    train(cfg("base", work / "base", 1), device=dev, progress=False)
    init = str(work / "base")
    train(cfg("pvi", work / "full", 20, init), device=dev, progress=False)
    part = train(cfg("pvi", work / "split", 20, init), device=dev, progress=False, stop_after=10)
    again = train(cfg("pvi", work / "split", 20, init), device=dev, progress=False, resume=True)
    full_curve = [r["loss"] for r in read_metrics(work / "full") if "loss" in r]
    split_curve = [r["loss"] for r in read_metrics(work / "split") if "loss" in r]
    a = load_file(last_checkpoint(work / "full/checkpoints").path / "model.safetensors")
    b = load_file(last_checkpoint(work / "split/checkpoints").path / "model.safetensors")
    max_diff = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    equal = full_curve == split_curve and a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    return {"steps": 20, "stopped_at": part.step, "resumed_to": again.step, "equal": bool(equal),
            "max_abs_weight_diff": max_diff, "losses_equal": full_curve == split_curve}  # fmt: skip


# ---- the run --------------------------------------------------------------------------------------


class Ctx:
    def __init__(self, args, device: torch.device, work: Path):
        from pvi_pipeline.encoders import spec_from_preset

        self.args, self.device, self.work = args, device, work
        self.paper = args.scale == "paper"
        self.names = PAPER if self.paper else TINY
        self.image = (480, 640) if self.paper else (48, 64)
        self.spec = {k: spec_from_preset(self.names[k]) for k in ("vjepa2", "vlm")}
        self.train_batch = args.train_batch or (16 if self.paper else 4)
        self.episodes = args.episodes or (3 if self.paper else 2)
        self.episode_length = max(self.train_batch, (2 * self.train_batch) // self.episodes + 1)
        self.t0 = time.monotonic()
        self.flops = flop_predictions(self.names)
        self.info: dict = {}

    @staticmethod
    def tiny_view(ctx):
        """A view of ctx with the tiny presets (the correctness section's cache)."""
        from pvi_pipeline.encoders import spec_from_preset

        view = object.__new__(Ctx)
        view.__dict__.update(ctx.__dict__)
        view.names, view.paper = TINY, False
        view.spec = {k: spec_from_preset(TINY[k]) for k in ("vjepa2", "vlm")}
        return view

    def remaining(self) -> float:
        return self.args.budget_s - (time.monotonic() - self.t0)

    def check_time(self) -> None:
        if self.remaining() <= 0:
            raise SectionTimeout("the run's --budget-s is spent")


def flop_predictions(names: dict) -> dict:
    """The FLOP model's TFLOP per window / sample (bench_train), for the columns beside the measurements."""
    from bench_train import dinov2_flops, pvi_step_flops, vjepa2_flops, vlm_flops

    from pvi_pipeline.encoders.registry import spec_from_preset
    from pvi_pipeline.models import ActionHeadConfig

    vj = spec_from_preset(names["vjepa2"]).to_dict()["config"]
    dino = spec_from_preset(names["dinov2"]).to_dict()
    vlm = spec_from_preset(names["vlm"]).to_dict()["config"]
    enc, aux_tokens = vjepa2_flops(vj, VIEWS, FRAMES)
    step = sum(pvi_step_flops(
        ActionHeadConfig.preset(names["head"], backbone_embedding_dim=vlm["language"]["hidden_size"]),
        vlm["max_tokens"], aux_tokens, vj["hidden_size"]).values())  # fmt: skip
    v = vlm_flops(vlm)
    return {
        "vjepa2": enc / 1e12,
        "dinov2": dinov2_flops(dino["config"], VIEWS, dino["preprocessing"]["crop"]) / 1e12,
        "vlm": v / 1e12,
        "pvi_step": step / 1e12,
        "online_over_cached": (enc + v + step) / step,
    }


SECTIONS = {
    "encoders": (section_encoders, 150),
    "train": (section_train, 240),
    "online": (section_online, 90),
    "serve": (section_serve, 150),
    "correctness": (section_correctness, 90),
}


def markdown(result: dict) -> str:
    info, s = result["device"], result["sections"]
    g3 = lambda v: "—" if v is None else f"{v:.3g}"  # noqa: E731
    f = lambda v, p=1: "—" if v is None else (f"{v:.{p}f}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = [
        f"Device: **{info.get('name')}** ({info['device']}, torch {info['torch']}, CUDA {info['cuda']}), "
        f"bf16 peak {f(info.get('bf16_peak_tflops'))} TFLOP/s. Scale: {result['scale']}. "
        f"Command: `{result['command']}`. Wall time {result['wall_s']:.0f} s.",
        "",
    ]
    for name, sec in s.items():
        lines.append(f"**{name}**: {sec['status']} ({sec.get('wall_s', 0):.0f} s)")
    enc = s.get("encoders", {}).get("rows", [])
    lines += [
        "",
        "| encoder | batch | windows/s | ms/call | peak GiB | FLOP model TFLOP/window |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['encoder']} | {r['batch']} | {f(r.get('windows_per_s'), 2)} | {f(r.get('ms_per_call'))} | "
              f"{f(r.get('peak_gib'), 2)} | {g3(r.get('predicted_tflop_per_window'))} |" for r in enc]  # fmt: skip
    tr = s.get("train", {}).get("rows", [])
    lines += ["", "| training step | batch | samples/s | data wait | peak GiB | FLOP model TFLOP/sample | MFU |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    lines += [f"| {r['run']} | {r.get('batch')} | {f(r.get('samples_per_s'), 2)} | "
              f"{f(100 * r['data_wait_share'] if 'data_wait_share' in r else None)} % | {f(r.get('peak_gib'), 2)} | "
              f"{g3(r.get('flop_model_tflop_per_sample'))} | {f(100 * r['mfu'] if r.get('mfu') else None)} % |"
              for r in tr]  # fmt: skip
    on = s.get("online", {})
    if "speedup" in on:
        lines += ["", f"Cache speed-up (PVI step, batch {on['batch']}): online {f(on['online_ms_per_step'])} ms / "
                  f"cached {f(on['cached_ms_per_step'])} ms = **{on['speedup']:.2f}x** (FLOP model: "
                  f"{f(on['predicted_speedup'], 2)}x)"]  # fmt: skip
    sv = s.get("serve", {})
    if "serve" in sv:
        lines += ["", "| one plan | n | p50 ms | p99 ms |", "|---|---|---|---|",
                  f"| in-process (RunPolicy) | {sv['in_process']['n']} | {f(sv['in_process']['p50_ms'])} | {f(sv['in_process']['p99_ms'])} |",
                  f"| through serve | {sv['serve']['n']} | {f(sv['serve']['p50_ms'])} | {f(sv['serve']['p99_ms'])} |"]  # fmt: skip
    co = s.get("correctness", {})
    if "forward" in co:
        lines += [
            "",
            f"Correctness ({co['note'] or 'device against CPU'}):",
            "",
            "| forward | dtype | max rel diff | tol | ok |",
            "|---|---|---|---|---|",
        ]
        lines += [
            f"| {r['what']} | {r['dtype']} | {r['max_rel_diff']:.2e} | {r['tol']:.0e} | {r['ok']} |"
            for r in co["forward"]
        ]
        rs = co["resume"]
        lines += ["", f"Kill/resume: 20 tiny PVI steps, stopped at {rs['stopped_at']}, resumed to {rs['resumed_to']}: "
                  f"identical to the uninterrupted run: **{rs['equal']}** (max |weight diff| {rs['max_abs_weight_diff']:.1e})"]  # fmt: skip
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True, help="folder for gpu_check.json and gpu_check.md")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument(
        "--scale", choices=["paper", "tiny"], default=None, help="default: paper on CUDA, tiny on CPU"
    )
    p.add_argument(
        "--work", type=Path, default=None, help="scratch on local disk (checkpoints, caches, runs)"
    )
    p.add_argument("--sections", default=",".join(SECTIONS))
    p.add_argument(
        "--budget-s",
        type=float,
        default=480.0,
        help="the whole run; sections left when it is spent are skipped",
    )
    p.add_argument("--quick", action="store_true", help="fewer repeats, steps and plans")
    p.add_argument(
        "--peak-tflops", type=float, default=None, help="bf16 peak of the device (default: by its name)"
    )
    p.add_argument("--enc-batches", type=int, nargs="+", default=None)
    p.add_argument("--vlm-batches", type=int, nargs="+", default=None)
    p.add_argument("--train-batch", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="timed training steps per run")
    p.add_argument("--warmup", type=int, default=None, help="untimed training steps first")
    p.add_argument("--online-steps", type=int, default=None)
    p.add_argument("--plans", type=int, default=None)
    p.add_argument("--warmup-plans", type=int, default=2)
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: 1 on CPU, all on CUDA)")
    args = p.parse_args(argv)
    q = args.quick
    args.scale = args.scale or ("paper" if args.device.startswith("cuda") else "tiny")
    args.repeats = args.repeats or (2 if q else 4)
    args.steps = args.steps or (3 if q else 6)
    args.warmup = args.warmup if args.warmup is not None else 2
    args.online_steps = args.online_steps or (1 if q else 3)
    args.plans = args.plans or (5 if q else 20)
    device = torch.device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads or 1)
    elif args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work or Path(tempfile.mkdtemp(prefix="gpu_check_"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PVI_CHECKPOINT_DIR", str(work / "checkpoints"))
    command = "python bench/gpu_check.py " + " ".join(argv if argv is not None else sys.argv[1:])
    t_start = time.monotonic()

    result = {"command": command, "scale": args.scale, "work": str(work), "sections": {}}
    ctx = Ctx(args, device, work)
    ctx.info = result["device"] = device_info(device, args.peak_tflops)
    result["flop_model"] = ctx.flops
    print(
        f"gpu_check: {ctx.info['name']} ({device}), scale {args.scale}, budget {args.budget_s:.0f} s, work {work}",
        flush=True,
    )

    def save():
        result["wall_s"] = time.monotonic() - t_start
        (args.out / "gpu_check.json").write_text(json.dumps(result, indent=2, default=str))
        (args.out / "gpu_check.md").write_text(markdown(result))

    if ctx.paper:
        t0 = time.perf_counter()
        try:
            with alarm(min(180.0, ctx.remaining())):
                result["checkpoints_s"] = write_random_checkpoints(
                    Path(os.environ["PVI_CHECKPOINT_DIR"]),
                    [PAPER["vjepa2"], PAPER["dinov2"], PAPER["vlm"]],
                    device,
                )
        except Exception as err:  # noqa: BLE001 -- recorded; every section then fails to load
            result["checkpoints_error"] = f"{type(err).__name__}: {err}"
        print(f"random checkpoints: {time.perf_counter() - t0:.1f} s", flush=True)
    wanted = [s for s in args.sections.split(",") if s]
    for name in wanted:
        fn, limit = SECTIONS[name]
        print(f"\n[{name}]", flush=True)
        t0 = time.perf_counter()
        sec: dict = {}
        try:
            with alarm(min(limit * (0.6 if q else 1.0) if ctx.paper else 300, ctx.remaining())):
                sec = fn(ctx)
            status = "ok" if sec.get("ok", True) else "ran; a check failed"
        except SectionTimeout as err:
            status = f"timeout: {err}"
        except Exception as err:  # noqa: BLE001 -- one section's failure must not cost the others
            status = f"error: {type(err).__name__}: {str(err)[:300]}"
            sec["traceback"] = traceback.format_exc()[-3000:]
        if status != "ok":
            print(f"  {status}", flush=True)
        sec.update(status=status, wall_s=time.perf_counter() - t0)
        if device.type != "cuda":
            sec["status"] = f"{status} (no CUDA: {args.device})"
        result["sections"][name] = sec
        if device.type == "cuda":
            torch.cuda.empty_cache()
        save()
    save()
    print("\n" + markdown(result), flush=True)
    return result


if __name__ == "__main__":
    main()
