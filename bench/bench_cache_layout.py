"""Cache layouts: bytes and files per sample, write and loader read rates, per setting.

    python bench/bench_cache_layout.py                         # every setting, tiny and paper
    python bench/bench_cache_layout.py --sizes paper --settings plain-files int8 --workers 2

Each setting is a synthetic store made by the real writer (seeded random features, crc32c on):
its large features quantized (`--storage`), compressed (`--compress`), sharded or not, with the
token count a shrink option leaves (`--pool 2` and `--last-tubelet-only` keep a quarter of an
8-frame V-JEPA2 window's tokens). Timed:

- write: `synthetic_arrays` excluded; quantizing (`cache.quantize.encode_arrays`, what the
  extract I/O thread does) and `write_unit` (encode, checksum, write, one sync per unit);
- read: one epoch of `CacheLoader` (random order, `--workers` reader threads, the checks, the
  batch stacked and dequantized on the CPU as `train --device cpu` does), warm page cache.

"tiny" is the tiny presets' shapes (V-JEPA2 192 x 64 float32, VLM 16 x 64 float32); "paper" is
vjepa2-vitg-384 at 8 frames (6912 x 1408 bf16, 19.5 MB) and vlm-groot-n1.5 (896 x 2048 bf16,
3.7 MB), V-JEPA2 + VLM only (the issue's 3 MB target covers those two). One markdown row each.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import tempfile
import time
from pathlib import Path

from pvi_pipeline.schemas.cache import NEW_STORE_SHARD_SAMPLES

SIZES = {
    "tiny": {"aux": ((192, 64), "float32"), "vlm": ((16, 64), "float32"), "units": 8, "length": 150},
    "paper": {"aux": ((6912, 1408), "bfloat16"), "vlm": ((896, 2048), "bfloat16"), "units": 2, "length": 48},
}

# name -> (token fraction kept, --storage, --compress, shard_samples)
S = NEW_STORE_SHARD_SAMPLES
SETTINGS = {
    "plain-files": (1, "", False, 0),  # stores made before shards: the reference
    "plain": (1, "", False, S),
    "zstd": (1, "", True, S),
    "int8": (1, "int8", False, S),
    "int8-g128": (1, "int8-g128", False, S),
    "fp8": (1, "fp8", False, S),
    "int4": (1, "int4", False, S),
    "pool2": (4, "", False, S),
    "last-tubelet": (4, "", False, S),
    "last-tubelet+int8": (4, "int8", False, S),
    "last-tubelet+int4": (4, "int4", False, S),
    "last-tubelet+int8,vl-int4": (4, "int8,vl_embs=int4", False, S),
}


def measure(
    work: Path,
    size: str,
    setting: str,
    workers: int,
    seed: int,
    shard_samples: int | None,
    length: int | None,
) -> dict:
    import numpy as np

    from pvi_pipeline.cache.loader import CacheLoader
    from pvi_pipeline.cache.quantize import encode_arrays
    from pvi_pipeline.cache.status import large_files
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.cache.synthetic import synthetic_arrays, synthetic_layout, synthetic_units
    from pvi_pipeline.schemas.keys import ACTION_DIM, STATE_DIM

    spec = SIZES[size]
    keep, storage, compress, shard = SETTINGS[setting]
    shard = shard if shard_samples is None or not shard else shard_samples
    spec = spec | ({"length": length} if length else {})
    (tokens, width), dtype = spec["aux"]
    aux = {"vjepa2": ((tokens // keep, width), dtype)}
    plain = synthetic_layout(num_episodes=spec["units"], aux=aux, vlm=spec["vlm"], shard_samples=shard)
    layout = synthetic_layout(
        num_episodes=spec["units"],
        aux=aux,
        vlm=spec["vlm"],
        shard_samples=shard,
        compress=compress,
        storage=storage,
    )
    units = synthetic_units(spec["units"], [spec["length"]] * spec["units"])
    stats = {
        "state": {"min": [-2.0] * STATE_DIM, "max": [2.0] * STATE_DIM},
        "action": {"min": [-2.0] * ACTION_DIM, "max": [2.0] * ACTION_DIM},
    }
    path = work / f"{size}-{setting}.zarr"
    store = CacheStore.create(path, layout, stats, units)
    write_s = 0.0
    for unit in store.units():
        arrays = synthetic_arrays(plain, unit, seed=seed)  # the encoder's values
        t0 = time.perf_counter()
        store.write_unit(unit, encode_arrays(layout.features, arrays))
        write_s += time.perf_counter() - t0
        del arrays
    store.rebuild_manifest()
    n = sum(u.num_samples for u in units)
    large = sum(f.bytes_per_sample for f in layout.features.values() if f.large)
    disk = sum(f.stat().st_size for _, f in _large_files(path, layout))
    rates = {}
    # dequantized on the CPU (train --device cpu), and handed out quantized (a GPU trainer: the
    # codes and scales go to the device, which dequantizes them)
    for dequantize in (True, False):
        loader = CacheLoader(
            path, aux=["vjepa2"], batch_size=16, seed=seed, num_workers=workers, dequantize=dequantize
        )
        next(loader)  # thread start-up
        t0 = time.perf_counter()
        for _ in range(-(-n // 16)):
            batch = next(loader)
        rates[dequantize] = -(-n // 16) * 16 / (time.perf_counter() - t0)
        loader.close()
        aux = batch["aux"]["vjepa2"]
        assert np.isfinite((aux if dequantize else aux.dequantize()).float().numpy()).all()
        if not layout.features["vjepa2"].quantized and not layout.features["vl_embs"].quantized:
            rates[False] = rates[True]
            break
    shutil.rmtree(path)
    return {
        "shard_samples": shard,
        "mb_per_sample": large / 1e6,
        "disk_mb_per_sample": disk / n / 1e6,
        "files_per_1000": 1000 * large_files(layout, units) / n,
        "write_per_s": n / write_s,
        "read_per_s": rates[True],
        "read_quantized_per_s": rates[False],
    }


def _large_files(path: Path, layout):
    for name, f in layout.features.items():
        if f.large:
            for folder in (d for d in (path / name).iterdir() if d.is_dir()):
                for chunk in folder.iterdir():
                    if chunk.name != "zarr.json":
                        yield name, chunk


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--workers", type=int, default=2, help="loader reader threads")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shard-samples", type=int, nargs="+", default=[None],
                   help="samples per shard file of the sharded settings (default: the setting's)")  # fmt: skip
    p.add_argument("--length", type=int, default=None, help="samples per unit (default: the size's)")
    args = p.parse_args()

    import torch

    from pvi_pipeline.errors import UserError

    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="bench_cache_layout_"))
    print("| sample | setting | shard samples | MB / sample (large) | on disk | large files / 1000 samples | "
          "write samples/s | loader samples/s | loader, quantized out |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    try:
        for size, setting, shard in itertools.product(args.sizes, args.settings, args.shard_samples):
            if shard is not None and not SETTINGS[setting][3]:
                continue  # a file per sample: no shard size to vary
            try:
                runs = [
                    measure(work, size, setting, args.workers, args.seed + i, shard, args.length)
                    for i in range(args.repeats)
                ]
            except UserError as err:  # e.g. groups of 128 channels in a 64-wide feature
                print(f"| {size} | {setting} | | n/a: {err} | | | | |", flush=True)
                continue
            r = runs[0]
            write = "–".join(f"{x['write_per_s']:.0f}" for x in runs)
            read = "–".join(f"{x['read_per_s']:.0f}" for x in runs)
            quantized = "–".join(f"{x['read_quantized_per_s']:.0f}" for x in runs)
            print(f"| {size} | {setting} | {r['shard_samples'] or '—'} | {r['mb_per_sample']:.3f} | "
                  f"{r['disk_mb_per_sample']:.3f} | {r['files_per_1000']:.1f} | {write} | {read} | {quantized} |",
                  flush=True)  # fmt: skip
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
