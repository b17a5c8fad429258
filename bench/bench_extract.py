"""Extraction throughput: windows/s, the share of wall time outside the encoders' forwards
(decode, preprocess, write; goal <= 20 %), and bytes on disk per sample vs the raw frames.

    python bench/bench_extract.py --episodes 3 --length 40 --frames 8 --threads 2

Writes a synthetic LeRobot dataset (data layer's writer) and extracts it with the tiny presets
(or --encoder/--vlm of your choice) into a fresh store, one process.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--length", type=int, default=40)
    p.add_argument("--image-size", default="96x128")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--encoder", action="append", default=None)
    p.add_argument("--vlm", default="vlm-tiny")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()

    import torch

    from pvi_pipeline.cache.extraction import ExtractJob, Extractor, make_plan, prepare_store, run_local
    from pvi_pipeline.data.lerobot import DatasetSchema, LeRobotWriter
    from pvi_pipeline.data.synthetic import random_episode
    from pvi_pipeline.schemas.keys import VIEWS

    torch.set_num_threads(args.threads)
    h, w = (int(x) for x in args.image_size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="bench_extract_"))
    try:
        ds = work / "ds"
        with LeRobotWriter(ds, DatasetSchema(fps=50, views=list(VIEWS), image_size=(h, w))) as writer:
            for e in range(args.episodes):
                frames, state, action = random_episode(args.length, VIEWS, (h, w), seed=e)
                writer.add_episode(frames, state, action, task="bench", seed=e)
        job = ExtractJob(
            datasets=[str(ds)],
            out=str(work / "cache.zarr"),
            encoders=args.encoder or ["vjepa2-tiny", "dinov2-tiny"],
            vlm=None if args.vlm == "none" else args.vlm,
            frames=args.frames,
            batch_size=args.batch_size,
            torch_threads=args.threads,
        )
        store = prepare_store(job, make_plan(job))
        extractor = Extractor(job, store)  # model load is not part of the per-window cost
        t0 = time.perf_counter()
        results = run_local(job, store, progress=False, extractor=extractor)
        wall = time.perf_counter() - t0
        windows = sum(r.samples for r in results)
        encode = sum(r.encode_s for r in results)
        disk = sum(
            f.stat().st_size
            for n in store.layout.features
            for f in (store.path / n).rglob("*")
            if f.is_file()
        )
        raw = windows * len(VIEWS) * h * w * 3
        print(f"encoders {job.encoders} vlm {job.vlm} T={args.frames} images {h}x{w} threads {args.threads}")
        print(f"windows: {windows} in {wall:.2f} s = {windows / wall:.1f} windows/s")
        print(
            f"encoder forwards: {encode:.2f} s; outside them (decode, preprocess, write): {1 - encode / wall:.0%} of wall time"
        )
        print(
            f"bytes on disk per sample: {disk / windows / 1e3:.1f} KB; raw uint8 frames of the anchor: {raw / windows / 1e3:.1f} KB "
            f"(ratio {disk / raw:.2f})"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
