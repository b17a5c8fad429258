"""Extraction throughput: windows/s, where the wall time outside the encoders goes (goal: <= 20 %),
and bytes on disk per sample vs the raw frames.

    python bench/bench_extract.py --episodes 12 --length 60 --frames 8 --threads 1
    python bench/bench_extract.py --episodes 6 --workers 2 --threads 1     # local processes
    python bench/bench_extract.py --profile 40                            # + cProfile top 40

Writes a synthetic LeRobot dataset (data layer's writer) and extracts it with the tiny presets
(or --encoder/--vlm of your choice) into a fresh store. Models are loaded before the clock starts.

What is counted as what (one worker, two threads):
  main thread       the model forwards (`encode_preprocessed` of each encoder and the VLM), the
                    window gather from preprocessed frames, finite checks and copies to numpy
  I/O thread        decode + `prepare_episode` (checks, windows, every frame preprocessed once)
                    of the next unit, chunk writes and commits of the previous ones: overlapped
                    with the forwards; in the wall time only where the main thread waits for it
  outside forward   1 - model forward / wall: everything but the encoders' own forward counts,
                    decode, preprocessing and writes included (as far as they are not hidden)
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
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (run_workers)")
    p.add_argument("--profile", type=int, default=0, help="print the cProfile top N (one worker)")
    args = p.parse_args()

    import torch

    from pvi_pipeline.cache.extraction import (
        ExtractJob,
        Extractor,
        make_plan,
        prepare_store,
        run_local,
        run_workers,
    )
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
        if args.workers == 1:
            extractor = Extractor(job, store)  # model load is not part of the per-window cost
            profiler = None
            if args.profile:
                import cProfile

                profiler = cProfile.Profile()
                profiler.enable()
            t0 = time.perf_counter()
            results = run_local(job, store, progress=False, extractor=extractor)
            wall = time.perf_counter() - t0
            if profiler is not None:
                import pstats

                profiler.disable()
                pstats.Stats(profiler).sort_stats("cumulative").print_stats(args.profile)
        else:
            t0 = time.perf_counter()  # includes spawning the workers and loading their models
            results = run_workers(job, store, args.workers, progress=False)
            wall = time.perf_counter() - t0
        markers = store.ledger.done().values()
        steady = max(m["committed_at"] for m in markers) - min(m["claimed_at"] for m in markers)
        windows = sum(r.samples for r in results)
        disk = sum(
            f.stat().st_size
            for n in store.layout.features
            for f in (store.path / n).rglob("*")
            if f.is_file()
        )
        raw = windows * len(VIEWS) * h * w * 3
        print(
            f"encoders {job.encoders} vlm {job.vlm} T={args.frames} images {h}x{w} "
            f"workers {args.workers} x torch threads {args.threads}; {len(results)} units"
        )
        print(
            f"windows: {windows} in {wall:.2f} s = {windows / wall:.1f} windows/s; first claim -> last commit "
            f"{steady:.2f} s = {windows / steady:.1f} windows/s"
        )
        if args.workers == 1:
            total = {}
            for r in results:
                for k, v in r.timings.items():
                    total[k] = total.get(k, 0.0) + v
            fwd, gather, wait_prep = total["encode_s"], total["gather_s"], total["wait_load_s"]
            per_model = ", ".join(
                f"{k[7:-2]} {v:.2f}" for k, v in total.items() if k.startswith("encode_") and k != "encode_s"
            )
            other = wall - fwd - gather - wait_prep
            print(
                f"main thread ({wall:.2f} s): model forward {fwd:.2f} s ({per_model}); window gather "
                f"{gather:.2f} s; waiting for the I/O thread's decode + preprocessing {wait_prep:.2f} s; "
                f"other {other:.2f} s (finite checks, copies to numpy, claims, waiting for the last commit)"
            )
            print(
                f"I/O thread (overlapped): decode {total['load_s']:.2f} s, preprocessing and checks "
                f"{total['prepare_s']:.2f} s, chunk writes {total.get('write_s', 0):.2f} s, "
                f"os.sync {total.get('sync_s', 0):.2f} s, commits {total.get('commit_s', 0):.2f} s"
            )
            print(f"outside the model forward: {1 - fwd / wall:.0%} of wall time (goal <= 20 %)")
        print(
            f"bytes on disk per sample: {disk / windows / 1e3:.1f} KB; raw uint8 frames of the anchor: "
            f"{raw / windows / 1e3:.1f} KB (ratio {disk / raw:.2f})"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
