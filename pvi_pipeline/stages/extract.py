"""`pvi-pipeline extract`: frozen V-JEPA2 / DINOv2 / VLM features of LeRobot datasets into a Zarr cache.

    pvi-pipeline extract --dataset demos/transfer_cube --out caches/tc.zarr --encoder vjepa2-tiny
    pvi-pipeline extract ... --workers 2                      # local processes
    pvi-pipeline extract ... --scheduler tcp://head:8786      # a running Dask cluster
    pvi-pipeline extract --dataset D --out S --encoder vjepa2-vitg-384 --frames 8 --dry-run
    pvi-pipeline extract ... --storage int8                   # int8 codes + a scale per token
    pvi-pipeline extract ... --storage vjepa2=int4,vl_embs=int8

Idempotent: re-running the same command skips committed episodes, redoes partial ones and
leaves no temp files; several such processes (on several machines) can share one store. A store
made with other settings is refused unless --overwrite. Layout: docs/cache_format.md.
"""

from __future__ import annotations

import time
from pathlib import Path

import typer

from pvi_pipeline.errors import PartialFailure, check_device, check_range, options_error
from pvi_pipeline.paths import check_out_folder
from pvi_pipeline.schemas.cache import NEW_STORE_SHARD_SAMPLES

_DATA = "Input and output"
_MODELS = "Models"
_SAMPLES = "What each sample holds"
_COMPUTE = "Compute and workers"


def command(
    dataset: list[Path] = typer.Option(
        ..., "--dataset", help="LeRobot dataset folder (repeat for several).", rich_help_panel=_DATA
    ),
    out: Path = typer.Option(
        ..., "--out", help="The cache store to write (a .zarr folder).", rich_help_panel=_DATA
    ),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Delete a store made with other settings and start again.",
        rich_help_panel=_DATA,
    ),
    dry_run: bool = typer.Option(
        False,
        "--dry-run",
        help="Print units, samples, bytes and read bandwidth; write nothing. Sizes follow --device: "
        "the paper presets store bf16 on cuda (add --device cuda to plan a GPU run from a CPU node).",
        rich_help_panel=_DATA,
    ),
    samples_per_s: float = typer.Option(
        100.0,
        "--samples-per-s",
        help="Trainer speed for the dry-run bandwidth estimate.",
        rich_help_panel=_DATA,
    ),
    encoder: list[str] = typer.Option(
        ["vjepa2-tiny"],
        "--encoder",
        help="Encoder preset (vjepa2-tiny, dinov2-tiny, vjepa2-vitg-384, dinov2-giant) or local HF "
        "folder; repeat for several. The cache names its features vjepa2 / dinov2 (train --aux).",
        rich_help_panel=_MODELS,
    ),
    vlm: str = typer.Option(
        "vlm-tiny",
        "--vlm",
        help="VLM preset (vlm-tiny, vlm-groot-n1.5) or folder; 'none' stores no VLM embeddings.",
        rich_help_panel=_MODELS,
    ),
    checkpoint_dir: Path | None = typer.Option(
        None,
        "--checkpoint-dir",
        help="Folder with real checkpoints (one sub-folder per preset).",
        rich_help_panel=_MODELS,
    ),
    frames: int = typer.Option(
        8,
        "--frames",
        help="Frames per window T (sampled at 4 fps, ending at the anchor frame).",
        rich_help_panel=_SAMPLES,
    ),
    anchor_stride: int = typer.Option(
        1,
        "--anchor-stride",
        help="One sample every K frames (K-fold smaller cache).",
        rich_help_panel=_SAMPLES,
    ),
    pool: int = typer.Option(
        1,
        "--pool",
        help="Average-pool P x P spatial tokens (P^2-fold smaller encoder features).",
        rich_help_panel=_SAMPLES,
    ),
    last_tubelet_only: bool = typer.Option(
        False,
        "--last-tubelet-only",
        help="V-JEPA2: keep only the newest tubelet's tokens.",
        rich_help_panel=_SAMPLES,
    ),
    compress: bool = typer.Option(
        False,
        "--compress",
        help="Blosc-zstd level 1 + shuffle on large features (smaller files, slower reads).",
        rich_help_panel=_SAMPLES,
    ),
    storage: str = typer.Option(
        "native",
        "--storage",
        help="How large features are stored: one type for all (--storage int8) or per feature "
        "(--storage vjepa2=int4,vl_embs=int8). native: the encoder's dtype, exact (fp32 4 B, "
        "bf16 2 B per value). int8: 1 B per value + a float16 scale per token, error <= "
        "max|x_token|/254. int8-gN (e.g. int8-g128): a scale per N channels. fp8: float8 e4m3, 1 B + a scale per "
        "token, error <= |x|/16. int4: 0.5 B + a scale per 32 channels (int4-gN: per N), error <= "
        "max|x_group|/14. The loader dequantizes each batch (on the GPU when training there); "
        "--dry-run shows the bytes. Layout: docs/cache_format.md.",
        rich_help_panel=_SAMPLES,
    ),
    shard_samples: int = typer.Option(
        NEW_STORE_SHARD_SAMPLES,
        "--shard-samples",
        help="Samples of one episode per shard file of each large feature (partial reads: a sample "
        "read reads only its bytes); 0: one file per sample. A store keeps the layout it was made with.",
        rich_help_panel=_SAMPLES,
    ),
    device: str = typer.Option(
        "cpu", "--device", help="Device for the encoders (cpu, cuda, cuda:1).", rich_help_panel=_COMPUTE
    ),
    batch_size: int = typer.Option(
        16,
        "--batch-size",
        help="Windows per encoder forward (at most what the device's free memory holds).",
        rich_help_panel=_COMPUTE,
    ),
    workers: int = typer.Option(
        1, "--workers", help="Local worker processes (each loads the models once).", rich_help_panel=_COMPUTE
    ),
    threads: int | None = typer.Option(
        None,
        "--threads",
        help="Torch threads per worker (default 1); keep workers x threads <= cores.",
        rich_help_panel=_COMPUTE,
    ),
    scheduler: str | None = typer.Option(
        None,
        "--scheduler",
        help="Address of a running Dask scheduler, tcp://HOST:PORT.",
        rich_help_panel=_COMPUTE,
    ),
    lease_timeout: float = typer.Option(
        600.0,
        "--lease-timeout",
        help="Seconds after which an unrenewed unit claim is taken over.",
        rich_help_panel=_COMPUTE,
    ),
) -> None:
    """Extract frozen encoder features of every episode into a Zarr cache (one work unit per episode)."""
    from pydantic import ValidationError

    from pvi_pipeline.cache.extraction import ExtractJob

    for flag, value, lo in (
        ("--frames", frames, 1),
        ("--anchor-stride", anchor_stride, 1),
        ("--pool", pool, 1),
        ("--batch-size", batch_size, 1),
        ("--workers", workers, 1),
        ("--threads", threads, 1),
        ("--lease-timeout", lease_timeout, 0.1),
        ("--samples-per-s", samples_per_s, 0.01),
    ):
        if value is not None:
            check_range(flag, value, lo)
    try:
        job = ExtractJob(
            datasets=[str(d) for d in dataset],
            out=str(out),
            encoders=list(encoder),
            vlm=None if vlm.lower() == "none" else vlm,
            frames=frames,
            anchor_stride=anchor_stride,
            pool=pool,
            last_tubelet_only=last_tubelet_only,
            compress=compress,
            lease_timeout_s=lease_timeout,
            checkpoint_dir=str(checkpoint_dir) if checkpoint_dir else None,
            device=device,
            batch_size=batch_size,
            torch_threads=threads,
            storage=_storage_option(storage),
            shard_samples=shard_samples,
        )
    except ValidationError as err:
        raise options_error("extract", err) from None
    text, failed = run(
        job,
        workers=workers,
        scheduler=scheduler,
        overwrite=overwrite,
        dry_run=dry_run,
        samples_per_s=samples_per_s,
    )
    typer.echo(text)
    if failed:
        raise PartialFailure(
            f"{failed} unit(s) failed (listed above); fix them and re-run the same command: it redoes "
            "only what is not committed"
        )


def run(
    job,
    workers: int = 1,
    scheduler=None,
    overwrite: bool = False,
    dry_run: bool = False,
    progress: bool = True,
    samples_per_s: float = 100.0,
) -> tuple[str, int]:
    """Plan, create the store, run the units, rebuild the manifest. Returns (summary, failed units).

    Every refusal (a bad flag, device, name or --out) comes before the store is touched."""
    from pvi_pipeline.cache import extraction as ex
    from pvi_pipeline.cache.ledger import write_json_atomic
    from pvi_pipeline.cache.status import plan_text

    check_range("--workers", workers, 1)
    check_names(job)
    # a new store (or --overwrite) is written at once; a finished one may be read-only
    fresh = overwrite or not (Path(job.out) / "zarr.json").exists()
    check_out_folder(job.out, "the cache store (e.g. caches/tc.zarr)", writable=fresh and not dry_run)
    if not dry_run:  # a dry run may plan a GPU run from a CPU node
        check_device(job.device)
    # A dry run plans from configs alone: it never hashes (possibly multi-GB) weights.
    plan = ex.make_plan(job, identities=False if dry_run else None)
    notes = "".join(f"note: {n}\n" for n in plan.notes)
    if dry_run:
        return notes + plan_text(plan.layout, plan.units, samples_per_s), 0
    ex.check_batch_size(job, plan, workers if scheduler is None else 1)
    store = ex.prepare_store(job, plan, overwrite=overwrite)
    if not ex.pending_units(store):  # loads no model, decodes nothing
        return notes + already_complete(store), 0
    check_out_folder(store.path, "the cache store")  # a finished store may be read-only; this one is written
    write_json_atomic(Path(job.out) / "extract.json", job.model_dump(mode="json"))
    start = time.perf_counter()
    if scheduler is not None:
        results = ex.run_dask(job, store, scheduler, progress)
    elif workers > 1:
        results = ex.run_workers(job, store, workers, progress)
    else:
        results = ex.run_local(job, store, progress)
    store.rebuild_manifest()
    store.sweep_litter()
    text, failed = ex.summarize(store, results, time.perf_counter() - start)
    return notes + text, failed


def _storage_option(text: str) -> str:
    """--storage as ExtractJob keeps it: "" for the default (plain), else the canonical items
    ("int8", "vjepa2=int4-g32,vl_embs=int8"); a bad type is a UserError here."""
    from pvi_pipeline.cache.quantize import parse_storage_option
    from pvi_pipeline.schemas.cache import PLAIN_STORAGE

    choice = parse_storage_option(text)
    if choice.get("*", PLAIN_STORAGE) == PLAIN_STORAGE:  # plain is the default: leave it unsaid
        choice = {k: v for k, v in choice.items() if v != PLAIN_STORAGE}
    return ",".join(v if k == "*" else f"{k}={v}" for k, v in choice.items())


def check_names(job) -> None:
    """--encoder and --vlm name an encoder and a VLM (presets or folders), else a UserError that
    says which and suggests the closest preset."""
    from pvi_pipeline.encoders import check_encoder_name, check_vlm_name

    for name in job.encoders:
        check_encoder_name(name)
    if job.vlm:
        check_vlm_name(job.vlm)


def already_complete(store) -> str:
    """The message of a re-run on a complete store (the manifest is rebuilt if a killed run
    left it behind the markers)."""
    units = store.units()
    if store.manifest().num_rows != sum(u.num_samples for u in units):
        store.rebuild_manifest()
    return (
        f"{store.path}: {len(units)} of {len(units)} units already committed with these settings; "
        f"nothing to do (details: pvi-pipeline status {store.path})"
    )
