"""Milliseconds per window (3 views x 8 frames) for each tiny encoder preset, and the VLM.

    python bench/bench_encoders.py                     # 480x640 frames (the paper's raw size)
    python bench/bench_encoders.py --height 240 --width 320 --batch 8 --repeats 5

Prints one line per preset: ms per call and ms per window (call time / batch), median of the
repeats after one warm-up call. Single torch thread unless --threads says otherwise.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from pvi_pipeline.encoders import load_encoder, load_vlm


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["vjepa2-tiny", "dinov2-tiny", "vlm-tiny"])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    g = torch.Generator().manual_seed(0)
    shape = (args.batch, args.views, args.frames, args.height, args.width, 3)
    frames = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    instructions = ["transfer the cube to the other arm"] * args.batch
    print(f"frames {tuple(shape)}, threads {args.threads}, median of {args.repeats}")
    for name in args.presets:
        if name.startswith("vlm"):
            vlm = load_vlm(name)
            ms = median_ms(lambda vlm=vlm: vlm.encode(frames[:, :, -1], instructions), args.repeats)
            out = f"[{args.batch}, {vlm.max_tokens}, {vlm.width}]"
        else:
            enc = load_encoder(name)
            ms = median_ms(lambda enc=enc: enc.encode(frames), args.repeats)
            out = f"[{args.batch}, {enc.tokens(args.frames, args.views)}, {enc.width}]"
        print(f"{name:16s} out {out:18s} {ms:8.2f} ms/call  {ms / args.batch:8.2f} ms/window")


if __name__ == "__main__":
    main()
