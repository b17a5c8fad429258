"""Cache file layout: write and random-read rates, files per 1000 samples, by shard size.

    python bench/bench_cache_layout.py                       # tiny and paper-size samples
    python bench/bench_cache_layout.py --sizes paper --shards 0 256 --cold

For each shard size (`shard_samples`, 0 = one chunk file per sample, the layout of stores made
before shards) and sample size it builds a synthetic store with the real writer (seeded random
bf16 / float32 features, crc32c on), timing `write_unit` (encode, checksum, write, one sync per
unit), then reads every committed sample once in a seeded random order through
`CacheStore.read_sample` (what the loader's reader threads call: checksum and value checks
included) on one thread. `--cold` drops the page cache before the read (needs root); otherwise
the read is warm (the store was just written). Prints one markdown row per setting.

Sample sizes: "tiny" is the tiny presets' V-JEPA2 tokens (192 x 64 float32) and VLM embeddings
(16 x 64 float32); "paper" is vjepa2-vitg-384's 6912 x 1408 bf16 (19.5 MB) and vlm-groot-n1.5's
embeddings (1280 x 1536 bf16 here, 3.9 MB; the dry-run of docs/cache_format.md gives 3.7 MB).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

SIZES = {
    "tiny": {"aux": ((192, 64), "float32"), "vlm": ((16, 64), "float32"), "units": 8, "length": 150},
    "paper": {"aux": ((6912, 1408), "bfloat16"), "vlm": ((1280, 1536), "bfloat16"), "units": 2, "length": 40},
}


def drop_page_cache() -> None:
    os.sync()
    subprocess.run(["sh", "-c", "echo 3 > /proc/sys/vm/drop_caches"], check=True)


def measure(work: Path, size: str, shard: int, cold: bool, seed: int) -> dict:
    from pvi_pipeline.cache.shards import INDEX_CACHE
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.cache.synthetic import synthetic_arrays, synthetic_layout, synthetic_units

    spec = SIZES[size]
    layout = synthetic_layout(
        num_episodes=spec["units"], aux={"vjepa2": spec["aux"]}, vlm=spec["vlm"], shard_samples=shard
    )
    units = synthetic_units(spec["units"], [spec["length"]] * spec["units"])
    path = work / f"{size}-{shard}.zarr"
    store = CacheStore.create(path, layout, {}, units)
    write_s = 0.0
    for unit in store.units():
        arrays = synthetic_arrays(layout, unit, seed=seed)
        t0 = time.perf_counter()
        store.write_unit(unit, arrays)
        write_s += time.perf_counter() - t0
        del arrays
    store.rebuild_manifest()
    n = sum(u.num_samples for u in units)
    files = sum(
        1 for f in ("vjepa2", "vl_embs") for d in (path / f).iterdir() for c in d.iterdir() if c.name != "zarr.json"
    )
    if cold:
        drop_page_cache()
    INDEX_CACHE._indexes.clear()
    order = [(u.id, r) for u in store.units() for r in range(u.num_samples)]
    np.random.default_rng(seed).shuffle(order)
    arrays = {(f, u.id): store.open_array(f, u.id) for f in ("vjepa2", "vl_embs") for u in store.units()}
    t0 = time.perf_counter()
    for unit, row in order:
        for f in ("vjepa2", "vl_embs"):
            store.read_sample(f, unit, row, arrays[(f, unit)])
    read_s = time.perf_counter() - t0
    shutil.rmtree(path)
    return {
        "size": size,
        "shard_samples": shard,
        "mb_per_sample": layout.bytes_per_sample / 1e6,
        "files_per_1000": 1000 * files / n,
        "write_per_s": n / write_s,
        "read_per_s": n / read_s,
        "read_mb_s": n * layout.bytes_per_sample / 1e6 / read_s,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    p.add_argument("--shards", nargs="+", type=int, default=[0, 16, 64, 256])
    p.add_argument("--cold", action="store_true", help="drop the page cache before each read (root)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    import torch

    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="bench_cache_layout_"))
    print("| sample | shard_samples | MB/sample | large files / 1000 samples | write samples/s | "
          "random read samples/s (MB/s) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    try:
        for size in args.sizes:
            for shard in args.shards:
                runs = [measure(work, size, shard, args.cold, args.seed + i) for i in range(args.repeats)]
                w = "–".join(f"{r['write_per_s']:.0f}" for r in runs)
                rd = "–".join(f"{r['read_per_s']:.0f}" for r in runs)
                mb = "–".join(f"{r['read_mb_s']:.0f}" for r in runs)
                r = runs[0]
                print(f"| {size} | {shard or 'none (file per sample)'} | {r['mb_per_sample']:.2f} | "
                      f"{r['files_per_1000']:.0f} | {w} | {rd} ({mb}) |", flush=True)  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
