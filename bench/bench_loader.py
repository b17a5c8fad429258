"""CacheLoader throughput: samples/s and the share of time spent waiting for data.

    python bench/bench_loader.py --episodes 8 --length 100 --tokens 2187 --width 1536 --batches 30

Builds a synthetic store (real writer, seeded random bf16 features of the given size) and reads
`--batches` batches with `--workers` reader threads. The page cache is warm after the write, so
this is the warm number; evict the store first for a cold one.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--length", type=int, default=100)
    p.add_argument("--tokens", type=int, default=576)
    p.add_argument("--width", type=int, default=384)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--step-ms", type=float, default=0.0, help="simulated training step between batches")
    args = p.parse_args()

    import torch

    from pvi_pipeline.cache.loader import CacheLoader
    from pvi_pipeline.cache.synthetic import make_synthetic_store

    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    try:
        store = make_synthetic_store(
            work / "c.zarr",
            num_episodes=args.episodes,
            lengths=[args.length] * args.episodes,
            aux={"vjepa2": ((args.tokens, args.width), "bfloat16")},
            vlm=((16, 64), "float32"),
        )
        mb = store.layout.bytes_per_sample / 1e6
        t0 = time.perf_counter()
        loader = CacheLoader(store.path, aux=["vjepa2"], batch_size=args.batch_size, num_workers=args.workers)
        startup = time.perf_counter() - t0
        next(loader)  # first batch: thread start-up
        loader.data_wait_s = 0.0
        t0 = time.perf_counter()
        for _ in range(args.batches):
            next(loader)
            if args.step_ms:
                time.sleep(args.step_ms / 1e3)
        wall = time.perf_counter() - t0
        n = args.batches * args.batch_size
        print(
            f"{store.manifest().num_rows} samples of {mb:.2f} MB; loader start-up {startup:.2f} s; {args.workers} reader threads"
        )
        print(
            f"{n / wall:.0f} samples/s ({n * mb / wall:.0f} MB/s); data wait {loader.data_wait_s:.2f} s = "
            f"{loader.data_wait_s / wall:.0%} of {wall:.2f} s"
        )
        loader.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
