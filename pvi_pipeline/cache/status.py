"""`store_status(path)`: done / claimed / failed / pending units, bytes and ETA of a store
(what `pvi-pipeline status STORE` prints), `verify_store` (`status STORE --verify`), and
`plan_text` for `extract --dry-run`."""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from pvi_pipeline.cache.store import CacheStore, CorruptChunk
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.cache import CacheLayout, UnitSpec

# Reader threads of `status --verify`: reads, crc32c and the value check release the GIL.
VERIFY_THREADS = min(4, os.cpu_count() or 1)
# Damaged units whose done markers the error lists by path; beyond, it says which file to delete.
LISTED_MARKERS = 3


def _bytes_on_disk(path: Path) -> int:
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.stat(os.path.join(dirpath, f)).st_size
            except FileNotFoundError:
                pass
    return total


def human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.1f} TB"


def _made_by(spec: dict) -> str:
    """' (preset)' of an encoder or VLM spec, or its model type; '' if it names neither."""
    name = spec.get("preset") or spec.get("model_type")
    return f" ({name})" if name else ""


def store_status(path: str | os.PathLike) -> str:
    """A few lines: unit counts by state, samples, bytes on disk, rate and ETA, failures."""
    store = CacheStore.open(path)
    units = store.units()
    done = store.ledger.done()
    failed = store.ledger.failed()
    claimed = store.ledger.claimed()
    committed = {u.id for u in units if u.id in done}
    live = {u for u, i in claimed.items() if not i["stale"] and u not in committed}
    stale = {u for u, i in claimed.items() if i["stale"] and u not in committed}
    bad = {u for u in failed if u not in committed and u not in live}
    pending = [u for u in units if u.id not in committed and u.id not in live and u.id not in bad]
    samples_done = sum(done[u]["num_samples"] for u in committed)
    samples_all = sum(u.num_samples for u in units)
    disk = _bytes_on_disk(store.path)
    state = "complete" if len(committed) == len(units) else f"{len(committed) / max(1, len(units)):.0%} done"
    # encoders by their feature name, the one train --aux / probe --feature take (encoders/names.py)
    models = [f"{n}{_made_by(e)}" for n, e in store.encoders.items()]
    vlm = f"; VLM: vl_embs{_made_by(store.vlm)}" if store.vlm else ""
    w, shrink = store.window, store.layout.shrink
    lines = [
        f"cache {store.path}: {state}  (fingerprint {store.fingerprint})",
        f"encoder features (--aux): {', '.join(models) or 'none'}{vlm}",
        f"window {w['num_frames']} frames at {w['sample_fps']:g} fps, anchor stride {shrink.anchor_stride}",
        f"units: {len(committed)} done, {len(live)} claimed, {len(bad)} failed, {len(pending)} pending "
        f"(of {len(units)}){f'; {len(stale)} stale leases' if stale else ''}",
        f"samples: {samples_done} / {samples_all} committed; {human_bytes(disk)} on disk"
        + (f" ({human_bytes(disk / samples_done)} per sample)" if samples_done else ""),
        storage_line(store.layout),
        checksum_line(store.layout),
        files_line(store.layout, units),
    ]
    times = sorted(done[u].get("committed_at", 0) for u in committed)
    left = len(units) - len(committed) - len(bad)  # failed units wait for a re-run
    if len(times) >= 2 and left > 0:
        span = times[-1] - times[0]
        rate = (len(times) - 1) / span if span > 0 else 0.0  # units per second over the run so far
        eta = left / rate if rate > 0 else float("inf")
        lines.append(
            f"rate {rate * 60:.1f} units/min; ETA {eta / 60:.1f} min (last commit {time.time() - times[-1]:.0f} s ago)"
        )
    for u in sorted(bad):
        lines.append(f"  failed: {failed[u]['reason']}")  # the reason names unit, episode, file
    for u in sorted(live):
        info = claimed[u]
        lines.append(f"  claimed {u}: {info['host']} pid {info['pid']}, renewed {info['age_s']:.0f} s ago")
    return "\n".join(lines)


def checksum_line(layout: CacheLayout) -> str:
    """What guards the large-feature chunk files of a store made with `layout`."""
    if layout.checksum == "crc32c":
        return "chunk checksums: crc32c on every large-feature chunk, checked on every read"
    return (
        "chunk checksums: none (a store made before them): sizes and values are checked on read, "
        "a flipped byte that leaves a plausible value is not"
    )


def large_files(layout: CacheLayout, units: list[UnitSpec]) -> int:
    """Chunk or shard files the large features of `units` take (zarr.json files left out)."""
    per = layout.shard_samples
    large = sum(f.large for f in layout.features.values())
    return large * sum(-(-u.num_samples // per) if per else u.num_samples for u in units)


def storage_line(layout: CacheLayout) -> str:
    """How the large features' values are stored (quantized: codes + scales, cache/quantize.py)."""
    quantized = [f"{n} {f.storage} -> {f.decoded_dtype}" for n, f in layout.features.items() if f.quantized]
    return "storage: " + (", ".join(quantized) or "plain (the encoders' dtypes)")


def files_line(layout: CacheLayout, units: list[UnitSpec]) -> str:
    n = sum(u.num_samples for u in units)
    files = large_files(layout, units)
    how = (
        f"up to {layout.shard_samples} samples per shard file"
        if layout.shard_samples
        else "one file per sample"
    )
    rate = f", {1000 * files / n:.1f} per 1000 samples" if n else ""
    return f"large-feature files: {files} ({how}{rate})"


def verify_store(
    path: str | os.PathLike, *, progress: bool = True, threads: int = VERIFY_THREADS
) -> tuple[str, UserError | None]:
    """Read and check every chunk file of every committed unit (`CacheStore.verify_unit`).

    Returns the report (one line per damaged file, naming unit, episode, sample and file) and,
    if any file is damaged, the one-line UserError to exit with. Units still being written are
    left out. Reads only: nothing in the store is written, moved or removed."""
    store = CacheStore.open(path)
    units = [u for u in store.units() if store.is_committed(u.id)]
    found: list[CorruptChunk] = []
    with _verify_bar(sum(u.num_samples for u in units), progress) as bar, ThreadPoolExecutor(threads) as pool:
        for unit, damaged in zip(units, pool.map(lambda u: store.verify_unit(u.id), units), strict=True):
            found += damaged
            bar.update(unit.num_samples)
            bar.set_postfix(damaged=len(found), refresh=False)
    small = sum(not f.large for f in store.layout.features.values())
    files = large_files(store.layout, units) + small * len(units)
    read = f"{len(units)} committed units, {files} chunk and shard files read"
    if not found:
        checked = "crc32c checksums, sizes, values" if store.layout.checksum == "crc32c" else "sizes, values"
        return f"verified {store.path}: {read}, all intact ({checked})", None
    bad = list(dict.fromkeys(err.unit for err in found))
    report = "\n".join([f"verify {store.path}: {read}"] + [f"  damaged: {err.where}" for err in found])
    advice = (
        store.redo_advice(bad)
        if len(bad) <= LISTED_MARKERS
        else f"to extract them again, delete {store.ledger.done_path('<unit>')} of each unit above "
        "and re-run the same `pvi-pipeline extract`"
    )
    named = ", ".join(bad[:8]) + (f" and {len(bad) - 8} more" if len(bad) > 8 else "")
    error = UserError(
        f"{store.path}: {len(found)} damaged file(s) in {len(bad)} of {len(units)} committed units "
        f"({named}; each listed above); {advice}"
    )
    return report, error


def _verify_bar(total: int, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="sample", desc="verify", dynamic_ncols=True, disable=not progress)


def _files_of(layout: CacheLayout, large: bool) -> str:
    if not large:
        return "1 shard per episode"
    return f"{layout.shard_samples} per shard file" if layout.shard_samples else "1 chunk file per sample"


def _against_plain(layout: CacheLayout, units: list[UnitSpec]) -> str:
    """These settings beside the same tokens stored plain, a file per sample (stores before #32)."""
    plain = sum(f.tensor_bytes_per_sample for f in layout.features.values() if f.storage != "scale")
    n = sum(u.num_samples for u in units)
    large = sum(f.large and f.storage != "scale" for f in layout.features.values())
    files = large_files(layout, units)
    return (
        f"against plain storage, a file per sample: {human_bytes(layout.bytes_per_sample)} vs "
        f"{human_bytes(plain)} per sample ({plain / layout.bytes_per_sample:.2f}x), "
        f"{files} vs {large * n} large-feature files"
    )


def plan_text(layout: CacheLayout, units: list[UnitSpec], samples_per_s: float = 100.0) -> str:
    """The dry-run report: units, samples, bytes per sample per feature, totals, read bandwidth."""
    n = sum(u.num_samples for u in units)
    per = layout.bytes_per_sample
    lines = [
        f"fingerprint {layout.fingerprint()}",
        f"units (episodes): {len(units)}; frames: {sum(u.num_frames for u in units)}; "
        f"samples: {n} (anchor stride {layout.shrink.anchor_stride})",
        "bytes per sample:",
    ]
    for name, f in sorted(layout.features.items(), key=lambda kv: -kv[1].bytes_per_sample):
        lines.append(
            f"  {name:<14} {f.storage if f.quantized else f.logical_dtype:<9} {str(f.shape):<18} "
            f"{human_bytes(f.bytes_per_sample):>10}"
            f"   {_files_of(layout, f.large)}"
        )
    lines += [
        f"  {'total':<14} {'':<9} {'':<18} {human_bytes(per):>10}",
        f"total: {human_bytes(per * n)} uncompressed"
        + (" (blosc-zstd1 saves ~1.2x fp16 / ~1.4-1.8x bf16)" if layout.compress else ""),
        f"a trainer reading {samples_per_s:.0f} samples/s needs {human_bytes(per * samples_per_s)}/s of random reads",
        storage_line(layout),
        checksum_line(layout) + (" (4 B per sample)" if layout.checksum == "crc32c" else ""),
        files_line(layout, units),
        _against_plain(layout, units),
        "shrink options: --anchor-stride K divides samples by K; --pool P divides spatial tokens by P^2;"
        " --last-tubelet-only keeps 1 of T/2 V-JEPA2 time slots",
    ]
    return "\n".join(lines)
