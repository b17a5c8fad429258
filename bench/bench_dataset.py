"""Dataset size and speed: bytes per episode, write time and read (decode) time per episode.

    python bench/bench_dataset.py                       # synthetic frames, 3 views at 240x320
    python bench/bench_dataset.py --dataset data/demos  # read timings of an existing dataset

Synthetic frames are smooth gradients with a moving square (see data/synthetic.py); real
rendered scenes compress differently, so bytes from a `demos` dataset are the number to quote.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path


def dataset_bytes(root: Path) -> dict[str, int]:
    parts = {"data": 0, "videos": 0, "meta": 0}
    for path in root.rglob("*"):
        if path.is_file():
            top = path.relative_to(root).parts[0]
            parts[top] = parts.get(top, 0) + path.stat().st_size
    return parts


def bench_read(root: Path) -> None:
    from pvi_pipeline.data import video
    from pvi_pipeline.data.lerobot import load_episode, open_dataset

    open_dataset(root)  # first call pays the pyarrow imports
    t0 = time.perf_counter()
    info = open_dataset(root)
    ident = info.identity
    t_open = time.perf_counter() - t0
    video.DECODE_COUNTS.clear()
    t0 = time.perf_counter()
    for ep in info.episodes:
        load_episode(info, ep)
    t_read = time.perf_counter() - t0
    n = len(info.episodes)
    sizes = dataset_bytes(root)
    print(f"dataset {root}: {n} episodes, {info.num_frames} frames, views {info.views}")
    print(
        f"  bytes/episode: total {sum(sizes.values()) / n / 1e6:.2f} MB "
        f"(videos {sizes['videos'] / n / 1e6:.2f} MB, data {sizes['data'] / n / 1e3:.1f} kB, meta {sizes['meta'] / n / 1e3:.1f} kB)"
    )
    print(
        f"  open_dataset + identity ({ident}) {t_open * 1e3:.1f} ms; load_episode {t_read / n:.3f} s/episode "
        f"({sum(video.DECODE_COUNTS.values()) / t_read:.0f} decoded frames/s, "
        f"{sum(video.DECODE_COUNTS.values())} frames decoded for {info.num_frames * len(info.views)} needed)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", type=Path, help="existing dataset to read (skips the synthetic write)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--length", type=int, default=300, help="frames per synthetic episode")
    parser.add_argument("--image-size", default="240x320")
    parser.add_argument("--codec", default="libx264", help="libx264 (default) or libsvtav1")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    if args.dataset:
        bench_read(args.dataset)
        return

    from pvi_pipeline.data.lerobot import DatasetSchema, LeRobotWriter, VideoSpec
    from pvi_pipeline.data.synthetic import random_episode
    from pvi_pipeline.schemas.keys import VIEWS

    h, w = (int(v) for v in args.image_size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    try:
        spec = VideoSpec(codec=args.codec, crf=18 if args.codec == "libx264" else 30)
        schema = DatasetSchema(fps=50, views=list(VIEWS), image_size=(h, w), video=spec)
        episodes = [random_episode(args.length, VIEWS, (h, w), seed=e) for e in range(args.episodes)]
        t0 = time.perf_counter()
        with LeRobotWriter(tmp / "ds", schema) as writer:
            for frames, state, action in episodes:
                writer.add_episode(frames, state, action, task="bench")
        t_write = time.perf_counter() - t0
        print(
            f"write ({args.codec}, {len(VIEWS)} views {h}x{w}, {args.length} frames): "
            f"{t_write / args.episodes:.3f} s/episode incl. finalize"
        )
        bench_read(tmp / "ds")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
