"""The extraction job: plan the store, then run work units locally, in N processes or on Dask.

    job = ExtractJob(datasets=["demos/"], out="cache.zarr", encoders=["vjepa2-tiny"], vlm="vlm-tiny")
    plan = make_plan(job)                      # units, layout, sizes, weights identities (no model built)
    store = prepare_store(job, plan)           # coordinator: create once (or reopen)
    results = run_local(job, store)            # or run_workers(job, store, 4) / run_dask(job, store, addr)

Every driver runs the same steps per unit: claim the unit's lease, skip it if committed, load
the episode and prepare it (frames decoded once, every frame preprocessed once; on the worker's
I/O thread), encode it (`features.encode_prepared`, on the main thread; large outputs stream to a
`UnitWriter` on the I/O thread), commit (temp folders, one os.sync, rename, done marker),
release. `run_local` pipelines units: the next one decodes and preprocesses and the previous one
commits while the current one encodes. A failure marks the unit
failed with the reason and leaves everything committed untouched.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
import traceback
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from pvi_pipeline.cache.features import PreparedEpisode, encode_prepared, prepare_episode
from pvi_pipeline.cache.quantize import apply_storage, parse_storage_option, quantize_block
from pvi_pipeline.cache.store import CacheStore, LeaseLost, feature_spec_for
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.cache import (
    ENV_STATE_FEATURE,
    NEW_STORE_SHARD_SAMPLES,
    VLM_FEATURE,
    CacheLayout,
    DatasetRef,
    ShrinkOptions,
    UnitSpec,
)
from pvi_pipeline.schemas.keys import ACTION, OBS_ENV_STATE, OBS_STATE


class ExtractJob(BaseModel):
    """Resolved settings of one `pvi-pipeline extract` (written next to the store as extract.json)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    datasets: list[str]
    out: str
    encoders: list[str] = ["vjepa2-tiny"]
    vlm: str | None = "vlm-tiny"
    frames: int = Field(8, ge=1, description="window length T")
    sample_fps: float = Field(4.0, gt=0)
    action_horizon: int = Field(16, ge=1)
    anchor_stride: int = Field(1, ge=1)
    pool: int = Field(1, ge=1)
    last_tubelet_only: bool = False
    compress: bool = False
    lease_timeout_s: float = Field(600.0, gt=0)
    checkpoint_dir: str | None = None
    device: str = "cpu"
    batch_size: int = Field(16, ge=1, description="windows per encoder forward")
    torch_threads: int | None = Field(None, ge=1, description="per worker; default DEFAULT_TORCH_THREADS")
    storage: str = Field(
        "",
        description="--storage: storage type of the large features (cache/quantize.py), e.g. 'int8' "
        "or 'vjepa2=int4,vl_embs=int8'; empty: the encoders' dtypes (plain)",
    )

    shard_samples: int = Field(
        NEW_STORE_SHARD_SAMPLES, ge=0, description="large features: samples per shard file"
    )

    def key(self) -> str:
        # "storage" and "shard_samples" only where set: jobs made before them keep their key
        # (experiment cache names)
        exclude = {"storage"} if not self.storage else set()
        exclude |= {"shard_samples"} if self.shard_samples == NEW_STORE_SHARD_SAMPLES else set()
        return hashlib.sha256(self.model_dump_json(exclude=exclude).encode()).hexdigest()[:12]


@dataclass
class Plan:
    layout: CacheLayout
    units: list[UnitSpec]
    infos: list[Any]  # data.lerobot.DatasetInfo per dataset
    # Why an encoder's weights could not be identified (its spec then has identity ""); a plan
    # with any is fine for --dry-run and refused by `prepare_store`.
    unidentified: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # printed by the stage (e.g. a feature left out)


@dataclass
class UnitResult:
    unit: str
    status: str  # "done" | "skipped" | "failed" | "busy"
    samples: int = 0
    seconds: float = 0.0
    reason: str = ""
    encode_s: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # seconds by step (see _extract)


def unit_id(dataset_index: int, episode_index: int) -> str:
    return f"{dataset_index:02d}_{episode_index:06d}"


def _dtype_for(job: ExtractJob, name: str) -> str:
    from pvi_pipeline.encoders.presets import PRESETS

    tiny = (name in PRESETS and PRESETS[name].tiny) or name.endswith("-tiny")
    return "bfloat16" if job.device.startswith("cuda") and not tiny else "float32"


def _checkpoint_for(job: ExtractJob, name: str) -> str | None:
    if job.checkpoint_dir is None:
        return None
    sub = Path(job.checkpoint_dir) / name
    return str(sub if sub.is_dir() else job.checkpoint_dir)


def encoder_specs(job: ExtractJob, identities: bool | None = None) -> tuple[list[Any], Any | None, list[str]]:
    """(encoder specs, VLM spec or None, reasons some weights could not be identified).

    identities True: full specs with the weights identity (`checkpoint_spec`: tiny presets are
    written to disk, weights files hashed, no model built); a missing checkpoint raises.
    False: from the configs alone (identity "", no weights needed). None: full where the weights
    are found, else config-only with the reason returned (what --dry-run needs).
    """
    from pvi_pipeline.encoders import checkpoint_spec, spec_from_preset

    reasons: list[str] = []

    def spec(name: str, **options: Any) -> Any:
        dtype = _dtype_for(job, name)
        if identities is False:
            return spec_from_preset(name, dtype=dtype, **options)
        try:
            return checkpoint_spec(name, checkpoint=_checkpoint_for(job, name), dtype=dtype, **options)
        except UserError as err:
            if identities:
                raise
            reasons.append(str(err))
            return spec_from_preset(name, dtype=dtype, **options)

    specs = [spec(n, pool=job.pool, last_tubelet_only=job.last_tubelet_only) for n in job.encoders]
    vlm = spec(job.vlm) if job.vlm else None
    return specs, vlm, reasons


def _spec_dict(spec: Any) -> dict[str, Any]:
    # `checkpoint` (where the weights were found) is kept so eval can load them again, but the
    # fingerprint leaves it out: where the weights live is not what they compute.
    return spec.to_dict()


def env_state_dim(infos: list[Any]) -> tuple[int, str]:
    """(E, note): the width of the `environment_state` the store holds, 0 for none, and why a
    dataset's environment_state is left out. One store holds one layout: every dataset must have
    it with the same names."""
    layouts = {(i.env_state_dim, tuple(i.env_state_names)) for i in infos}
    if len(layouts) == 1:
        return layouts.pop()[0], ""
    if all(e == 0 for e, _ in layouts):
        return 0, ""
    have = {str(i.root): i.env_state_names or None for i in infos}
    return 0, f"{OBS_ENV_STATE} left out of the store: the datasets differ ({have})"


def make_plan(job: ExtractJob, num_views: int | None = None, identities: bool | None = None) -> Plan:
    """Units (one per episode per dataset), layout and feature shapes; builds no model.

    The layout records each encoder's full spec, its weights identity included, so the store's
    fingerprint changes with the weights. identities: see `encoder_specs` (None: identify what can
    be found, list the rest in `Plan.unidentified`; False: configs only, for a dry run).
    """
    from pvi_pipeline.data.lerobot import open_dataset
    from pvi_pipeline.data.windows import WindowSpec

    if not job.datasets:
        raise UserError("extract: give at least one --dataset")
    infos = [open_dataset(d) for d in job.datasets]
    views = {len(i.views) for i in infos}
    if len(views) != 1:
        raise UserError(
            f"extract: datasets have different numbers of camera views {sorted(views)}; one store needs one"
        )
    v = num_views or views.pop()
    window = WindowSpec(num_frames=job.frames, sample_fps=job.sample_fps, action_horizon=job.action_horizon)
    enc_specs, vlm_spec, unidentified = encoder_specs(job, identities)
    for s in enc_specs:
        if s.grid < 1:  # pooled away every token
            full = s.preprocessing.crop // s.patch_size
            raise UserError(
                f"--pool {job.pool} is out of range [1, {full}]: {s.name}'s patch grid is {full} x {full}"
            )
    names = [s.name for s in enc_specs]
    if len(set(names)) != len(names):
        raise UserError(f"extract: two --encoder give the same feature name {names}")

    features = {}
    for s in enc_specs:
        features[s.name] = feature_spec_for(
            s.name, (s.tokens(job.frames, v), s.width), s.out_dtype, "encoder"
        )
    if vlm_spec is not None:
        features[VLM_FEATURE] = feature_spec_for(
            VLM_FEATURE, (vlm_spec.max_tokens, vlm_spec.width), vlm_spec.out_dtype, "vlm"
        )
        features["vl_mask"] = feature_spec_for("vl_mask", (vlm_spec.max_tokens,), "bool", "data")
    state_dim = int(infos[0].features.get(OBS_STATE, {}).get("shape", [14])[0])
    action_dim = int(infos[0].features.get(ACTION, {}).get("shape", [14])[0])
    for name, shape, dt in (
        ("state", (state_dim,), "float32"),
        ("action", (job.action_horizon, action_dim), "float32"),
        ("action_mask", (job.action_horizon,), "bool"),
        ("episode_index", (), "int64"),
        ("frame_index", (), "int64"),
        ("task_index", (), "int64"),
    ):
        features[name] = feature_spec_for(name, shape, dt, "data")
    env_dim, env_note = env_state_dim(infos)
    if env_dim:  # a new small array only here: stores of other datasets keep their fingerprint
        features[ENV_STATE_FEATURE] = feature_spec_for(ENV_STATE_FEATURE, (env_dim,), "float32", "data")
    # --storage: quantized features become codes + a `<name>.scale` array (cache/quantize.py)
    features = apply_storage(features, parse_storage_option(job.storage))

    units = []
    for d, info in enumerate(infos):
        for ep, length in sorted(info.lengths.items()):
            n = len(range(0, length, job.anchor_stride))
            units.append(
                UnitSpec(
                    id=unit_id(d, ep), dataset_index=d, episode_index=ep, num_frames=length, num_samples=n
                )
            )
    layout = CacheLayout(
        datasets=[
            DatasetRef(
                root=str(Path(i.root).resolve()),
                identity=i.identity,
                fps=i.fps,
                num_episodes=len(i.episodes),
                tasks=i.tasks,
            )
            for i in infos
        ],
        encoders={s.name: _spec_dict(s) for s in enc_specs},
        vlm=_spec_dict(vlm_spec) if vlm_spec is not None else {},
        window=window.to_dict(),
        shrink=ShrinkOptions(
            anchor_stride=job.anchor_stride, spatial_pool=job.pool, last_tubelet_only=job.last_tubelet_only
        ),
        compress=job.compress,
        shard_samples=job.shard_samples,
        features=features,
    )
    return Plan(layout, units, infos, unidentified, [env_note] if env_note else [])


def dataset_stats(infos: list[Any], env_state: bool = False) -> dict[str, dict[str, list[float]]]:
    """Normalization stats of state and action (and with `env_state`, environment_state) over
    every frame of every dataset.

    Computed by the coordinator from the parquet rows (no video decoded) before workers start,
    so they are fixed in the root attributes. Only good episodes count: one whose rows are
    missing a column, have another width than info.json declares, hold NaN/inf, name a task
    the dataset does not have, or whose files fail their page checksums or the writer's sha256
    manifest is left out here, and its unit fails on its own, naming the file, episode and field.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from pvi_pipeline.data.lerobot import DatasetError, verify_episode_files
    from pvi_pipeline.data.stats import compute_stats

    columns = [OBS_STATE, ACTION] + ([OBS_ENV_STATE] if env_state else [])
    parts: dict[str, list[np.ndarray]] = {k: [] for k in columns}
    left_out: list[str] = []  # why episodes were left out, for the error when none is left
    for info in infos:
        wanted = set(info.episodes)
        dims = {k: int(info.features.get(k, {}).get("shape", [0])[0]) for k in columns}
        files = sorted({Path(info.locations[e].data_path) for e in wanted})  # under info.root already
        for path in files:
            try:
                tasked = "task_index" in pq.read_schema(path).names  # optional: load_episode reads 0
                table = pq.read_table(
                    path,
                    columns=[*parts, "episode_index", *["task_index"] * tasked],
                    page_checksum_verification=True,
                )
            except (pa.ArrowInvalid, KeyError, OSError) as err:  # missing, a column missing, damaged
                left_out.append(f"{path}: {str(err).splitlines()[0]}")
                continue
            eps = table.column("episode_index").to_numpy()
            for ep in np.unique(eps):
                rows = table.take(np.flatnonzero(eps == ep))
                task = rows.column("task_index")[0].as_py() if tasked else 0
                if int(ep) not in wanted or (info.tasks and task not in info.tasks):
                    continue
                try:
                    verify_episode_files(info, int(ep))
                except DatasetError as err:  # its files changed since they were written
                    left_out.append(str(err))
                    continue
                values = {}
                for key in parts:
                    flat = pc.list_flatten(rows.column(key)).to_numpy(zero_copy_only=False)
                    if flat.size != rows.num_rows * dims[key]:
                        break
                    values[key] = flat.reshape(rows.num_rows, dims[key]).astype(np.float64)
                else:
                    if all(np.isfinite(v).all() for v in values.values()):
                        for k, v in values.items():
                            parts[k].append(v)
    if not parts[OBS_STATE]:
        why = f"; e.g. {'; '.join(left_out[:2])}" if left_out else ""
        raise UserError(
            f"extract: no episode with finite state/action in {[str(i.root) for i in infos]}{why}"
        )
    names = {OBS_STATE: "state", ACTION: "action", OBS_ENV_STATE: ENV_STATE_FEATURE}
    return {names[k]: compute_stats(np.concatenate(v)) for k, v in parts.items()}


def prepare_store(job: ExtractJob, plan: Plan, overwrite: bool = False) -> CacheStore:
    """Coordinator: create the store's structure once (or reopen it; other settings refused)."""
    if plan.unidentified:
        raise UserError(
            "extract: the encoder weights must be found to make a store: " + "; ".join(plan.unidentified)
        )
    path = Path(job.out)
    if path.exists() and (path / "zarr.json").exists() and not overwrite:
        store = CacheStore.open(path, lease_timeout_s=job.lease_timeout_s)
        store.check_layout(plan.layout)
        return store
    stats = dataset_stats(plan.infos, env_state=ENV_STATE_FEATURE in plan.layout.features)
    return CacheStore.create(
        path, plan.layout, stats, plan.units, overwrite=overwrite, lease_timeout_s=job.lease_timeout_s
    )


# -- memory of the model forwards (the --batch-size bound) -------------------------------------------


# bytes per value by dtype name (the models' input and activation dtype is their output dtype)
_ITEM_BYTES = {"float32": 4, "bfloat16": 2, "float16": 2}


def _layer_bytes(tokens: int, hidden: int, mlp: int, item: int) -> int:
    """Activations of one transformer layer over `tokens` tokens at inference (one layer is
    alive at a time): residual stream, its normed copy, q, k, v and the attention output
    (6 x hidden), and the MLP's two intermediates. SDPA, transformers' default attention, does
    not hold the tokens x tokens score matrix."""
    return item * tokens * (6 * hidden + 2 * mlp)


def _encoder_window_bytes(spec: dict[str, Any], frames: int, views: int) -> int:
    cfg, crop = spec["config"], spec["preprocessing"]["crop"]
    item = _ITEM_BYTES.get(spec["out_dtype"], 4)
    seen = frames if spec["frames"] == "window" else 1
    tubelet = int(spec.get("tubelet_size", 1))
    grid = crop // spec["patch_size"]
    tokens = max(seen, tubelet) // tubelet * grid * grid  # per view, before pooling
    hidden = int(cfg["hidden_size"])
    mlp = int(cfg.get("intermediate_size") or hidden * cfg.get("mlp_ratio", 4))
    pixels = seen * 3 * crop * crop * item
    return views * (pixels + _layer_bytes(tokens, hidden, mlp, item))


def _vlm_window_bytes(spec: dict[str, Any]) -> int:
    cfg, size = spec["config"], spec["preprocessing"]["crop"]
    item = _ITEM_BYTES.get(spec["out_dtype"], 4)
    vision, language = cfg["vision"], cfg["language"]
    views = int(spec["num_views"])
    image = 3 * size * size * item + _layer_bytes(
        int(spec["image_tokens_per_view"]), int(vision["hidden_size"]), int(vision["intermediate_size"]), item
    )
    text = _layer_bytes(
        int(spec["max_tokens"]), int(language["hidden_size"]), int(language["intermediate_size"]), item
    )
    return views * image + text


def window_bytes(layout: CacheLayout, num_views: int) -> int:
    """Memory one window takes in the model forwards, estimated from the encoder and VLM specs:
    each model's input pixels and its widest layer's activations (measured: tiny presets at 8
    frames, 3 views, need about 2.3 MB a window; the estimate gives 2.4 MB)."""
    frames = int(layout.window["num_frames"])
    total = sum(_encoder_window_bytes(spec, frames, num_views) for spec in layout.encoders.values())
    if layout.vlm:
        total += _vlm_window_bytes(layout.vlm)
    return max(1, total)


def available_memory(device: str) -> int | None:
    """Bytes free for the forwards on `device`: the GPU's free memory, or this machine's
    available memory (within its cgroup limit); None if unknown."""
    if device.startswith("cuda"):
        import torch

        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    free = _meminfo_available()
    limit = _cgroup_room()
    if free is None or limit is None:
        return free if limit is None else limit
    return min(free, limit)


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _cgroup_room() -> int | None:
    """memory.max - memory.current of this process's cgroup (v2), None without a limit."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        return int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text())
    except (OSError, ValueError):
        return None


def check_batch_size(job: ExtractJob, plan: Plan, workers: int = 1) -> None:
    """UserError when --batch-size windows per forward, in every worker, would not fit in the
    memory free on the device (the range is computed from `window_bytes`)."""
    from pvi_pipeline.cache.status import human_bytes

    per_window = window_bytes(plan.layout, len(plan.infos[0].views))
    free = available_memory(job.device)
    if free is None:
        return
    most = max(1, free // (per_window * workers))
    if job.batch_size > most:
        per = f" per worker ({workers} workers)" if workers > 1 else ""
        raise UserError(
            f"--batch-size {job.batch_size} is out of range [1, {most}]: a window needs about "
            f"{human_bytes(per_window)} in the model forwards and {job.device} has {human_bytes(free)} "
            f"free{per}; use a smaller --batch-size"
        )


# -- the worker side ----------------------------------------------------------------------------


class Extractor:
    """Loaded encoders + VLM of one worker (loaded once, reused for every unit)."""

    def __init__(self, job: ExtractJob, store: CacheStore):
        import torch

        from pvi_pipeline.data.windows import WindowSpec
        from pvi_pipeline.encoders import load_encoder, load_vlm

        self.job = job
        self.window = WindowSpec.from_dict(store.window)
        self.encoders = [
            load_encoder(
                n,
                checkpoint=_checkpoint_for(job, n),
                device=job.device,
                dtype=getattr(torch, _dtype_for(job, n)),
                pool=job.pool,
                last_tubelet_only=job.last_tubelet_only,
            )
            for n in job.encoders
        ]
        self.vlm = (
            load_vlm(
                job.vlm,
                checkpoint=_checkpoint_for(job, job.vlm),
                device=job.device,
                dtype=getattr(torch, _dtype_for(job, job.vlm)),
            )
            if job.vlm
            else None
        )
        loaded = [(enc.name, enc.spec, store.encoders.get(enc.name, {})) for enc in self.encoders]
        if self.vlm is not None:
            loaded.append(("vlm", self.vlm.spec, store.vlm))
        for name, spec, recorded in loaded:
            # A worker on another machine (or after the checkpoint changed) must not mix weights.
            if recorded.get("identity") and spec.identity != recorded["identity"]:
                raise UserError(
                    f"{store.path}: encoder {name} loaded from {spec.checkpoint} has identity "
                    f"{spec.identity}; the store was planned with {recorded['identity']} "
                    f"(recorded in {store.path / 'zarr.json'}); use the same weights"
                )
        for enc in self.encoders:
            want = store.layout.features[enc.name]
            got = [enc.width, str(enc.out_dtype).removeprefix("torch.")]
            if [want.tensor_shape[-1], want.tensor_dtype] != got:  # quantized: what dequantizes
                raise UserError(
                    f"{store.path}: encoder {enc.name} gives width/dtype {got}, the store holds "
                    f"{[want.tensor_shape[-1], want.tensor_dtype]}; use the settings the store was made with"
                )

        self.features = set(store.layout.features)
        # One I/O thread per worker: decodes and preprocesses the next episode and writes chunk
        # files while this thread runs the model forwards. Both cores stay busy: decode, file
        # I/O and the few large preprocessing ops run with the GIL released.
        self.io = ThreadPoolExecutor(1, thread_name_prefix="extract-io")

    def prepare(self, episode) -> PreparedEpisode:
        prepared = prepare_episode(episode, self.encoders, self.vlm, self.window, self.job.anchor_stride)
        # environment_state goes in iff the store holds it (a store of mixed datasets does not)
        if ENV_STATE_FEATURE not in self.features:
            prepared.small.pop(ENV_STATE_FEATURE, None)
        elif ENV_STATE_FEATURE not in prepared.small:
            from pvi_pipeline.data.lerobot import DatasetError

            raise DatasetError(episode.source, episode.index, OBS_ENV_STATE, "missing; the store holds it")
        return prepared

    def encode(self, prepared: PreparedEpisode, timings: dict[str, float] | None = None, sink=None):
        return encode_prepared(
            prepared, self.encoders, self.vlm, batch_size=self.job.batch_size, timings=timings, sink=sink
        )


@dataclass
class _Claimed:
    """A unit this worker holds, its episode being decoded on the I/O thread."""

    unit: UnitSpec
    lease: Any
    started: float  # perf_counter
    claimed_at: float  # time.time(), into the done marker
    prepared: Future  # of (PreparedEpisode, seconds decoding)


def _load(job: ExtractJob, extractor: Extractor, unit: UnitSpec) -> tuple[PreparedEpisode, float]:
    """I/O thread: decode the episode, then check and preprocess it (`prepare_episode`)."""
    from pvi_pipeline.data.lerobot import load_episode

    t0 = time.perf_counter()
    episode = load_episode(job.datasets[unit.dataset_index], unit.episode_index)
    return extractor.prepare(episode), time.perf_counter() - t0


def _claim(job: ExtractJob, store: CacheStore, extractor: Extractor, unit: UnitSpec) -> _Claimed | UnitResult:
    """Claim the unit and start decoding it, or say why not ("busy" / "skipped")."""
    started = time.perf_counter()
    lease = store.ledger.claim(unit.id)
    if lease is None:
        return UnitResult(unit.id, "busy")
    if store.is_committed(unit.id):
        lease.release()
        return UnitResult(unit.id, "skipped")
    lease.keep_alive(max(0.05, job.lease_timeout_s / 3))
    return _Claimed(unit, lease, started, time.time(), extractor.io.submit(_load, job, extractor, unit))


# Encoded blocks may wait for the I/O thread up to this many bytes: it decodes and preprocesses
# the next episode (0.4 s for 300 tiny frames) before it gets to them, and a bound of 8 blocks
# stalled the encoders for about 9 % of the wall time on 300-frame episodes.
MAX_PENDING_WRITE_BYTES = 1 << 30


def _extract(job: ExtractJob, store: CacheStore, extractor: Extractor, c: _Claimed) -> Future:
    """Encode a claimed unit on this thread; its chunk writes and its commit queue on the I/O
    thread. Returns a future of the UnitResult, set once the unit is committed (or has failed);
    the lease is held until then."""
    unit, timings = c.unit, {}
    writer = None
    writes: list[Future] = []
    pending: deque[tuple[Future, int]] = deque()  # (write, bytes) not known to be done, oldest first

    def sink(name: str, lo: int, block: np.ndarray) -> None:
        writes.append(extractor.io.submit(_write_block, store, writer, name, lo, block))
        pending.append((writes[-1], block.nbytes))
        queued = sum(n for _, n in pending)
        while queued > MAX_PENDING_WRITE_BYTES:  # bound the bytes waiting in memory
            done, n = pending.popleft()
            done.result()
            queued -= n

    try:
        writer = store.unit_writer(unit)  # clears what a killed attempt left
        t0 = time.perf_counter()
        prepared, load_s = c.prepared.result()
        timings["wait_load_s"] = time.perf_counter() - t0
        timings["prepare_s"] = prepared.prepare_s
        timings["load_s"] = load_s - prepared.prepare_s  # decoding
        arrays = extractor.encode(prepared, timings, sink)
        if len(arrays["frame_index"]) != unit.num_samples:
            raise UserError(
                f"unit {unit.id}: {len(arrays['frame_index'])} samples, the plan says {unit.num_samples}"
            )
    except Exception as err:  # a bad episode (or a bug) fails this unit only
        wait(writes)
        return extractor.io.submit(_fail, job, store, writer, c, err)
    return extractor.io.submit(_commit, job, store, writer, c, arrays, writes, timings)


def _write_block(store: CacheStore, writer, name: str, lo: int, block: np.ndarray) -> None:
    """I/O thread: one encoded block into the unit's arrays; a quantized feature is quantized
    here (numpy, off the encoder thread) and written as codes and scales (cache/quantize.py)."""
    specs = store.layout.features
    spec = specs[name]
    logical = spec.decoded_dtype or spec.logical_dtype
    for feature, values in quantize_block(specs, name, block, logical).items():
        writer.write(feature, lo, values)


def _commit(job, store, writer, c: _Claimed, arrays, writes: list[Future], timings) -> UnitResult:
    """I/O thread: the unit's last writes, one sync, rename, done marker; then release."""
    unit = c.unit
    try:
        for f in writes:  # all done (one FIFO thread); re-raises a failed chunk write
            f.result()
        t0 = time.perf_counter()
        marker = writer.commit(arrays, lease=c.lease, extra={"timings": timings, "claimed_at": c.claimed_at})
        timings |= marker["timings"] | {"commit_s": time.perf_counter() - t0}
    except LeaseLost as err:
        c.lease.release()
        return UnitResult(unit.id, "busy", reason=str(err))
    except Exception as err:
        return _fail(job, store, writer, c, err)
    c.lease.release()
    return UnitResult(
        unit.id,
        "done",
        unit.num_samples,
        time.perf_counter() - c.started,
        encode_s=timings.get("encode_s", 0.0),
        timings=timings,
    )


def _fail(job, store, writer, c: _Claimed, err: Exception) -> UnitResult:
    if writer is not None:
        writer.abort()
    store.clear_unit(c.unit.id)
    reason = _reason(job, c.unit, err)
    store.ledger.mark_failed(c.unit.id, reason)
    c.lease.release()
    return UnitResult(c.unit.id, "failed", reason=reason, seconds=time.perf_counter() - c.started)


def run_unit(job: ExtractJob, store: CacheStore, extractor: Extractor, unit: UnitSpec) -> UnitResult:
    """Claim, extract, commit one unit. Never raises for a bad episode: it reports "failed"."""
    c = _claim(job, store, extractor, unit)
    if isinstance(c, UnitResult):
        return c
    return _extract(job, store, extractor, c).result()


def _reason(job: ExtractJob, unit: UnitSpec, err: Exception) -> str:
    from pvi_pipeline.data.lerobot import DatasetError

    where = f"unit {unit.id} (dataset {job.datasets[unit.dataset_index]}, episode {unit.episode_index})"
    if isinstance(err, (DatasetError, UserError)):
        return f"{where}: {err}"
    last = traceback.extract_tb(err.__traceback__)[-1]
    return f"{where}: {type(err).__name__}: {err} (at {Path(last.filename).name}:{last.lineno})"


# Torch threads per extract worker unless --threads says otherwise. Measured with
# bench/bench_extract.py (tiny presets, 3 views 96x128, T=8, 240 windows; steady windows/s from
# first claim to last commit) on the 2-core test machine while ~7 engineers shared it (load
# average 3.6-5), each config 4 times:
#   1 worker  x 1 thread : 46, 78, 75, 82   (CPU 8.4-8.7 s)
#   1 worker  x 2 threads: 95, 27, 5.6, 67  (CPU 10.4-25.9 s: OpenMP threads spin-wait on busy cores)
#   2 workers x 1 thread : 62, 101, 27, 63  (plus 6-22 s to spawn the workers and load models)
# One thread per worker had the best median and never collapsed; Dask's nanny forces 1 as well.
# Idle machine, after decode and preprocessing moved to the I/O thread (12 episodes x 60 frames):
# 1 x 1 thread 175 windows/s, 1 x 2 threads 142 (the I/O thread already uses the other core),
# 2 workers x 1 thread 218 from first claim to last commit, 89 counting the 4.8 s start-up.
# Never workers x threads > cores (3x slower, zarr_cache_bench.md §5.2).
DEFAULT_TORCH_THREADS = 1


def set_torch_threads(job: ExtractJob) -> int:
    """Set torch's intra-op threads of this worker process: job.torch_threads or the default."""
    import torch

    n = job.torch_threads or DEFAULT_TORCH_THREADS
    torch.set_num_threads(n)
    return n


def pending_units(store: CacheStore) -> list[UnitSpec]:
    done = set(store.ledger.done())
    return [u for u in store.units() if u.id not in done or not store.is_committed(u.id)]


def run_local(
    job: ExtractJob, store: CacheStore, progress: bool = True, extractor: Extractor | None = None
) -> list[UnitResult]:
    """This process works through every unit until each is committed or has failed once.

    Units another live worker holds are revisited until they are committed or their lease goes
    stale (then taken over), so independent processes on several machines can share a store.
    """
    todo = pending_units(store)
    results: dict[str, UnitResult] = {}
    if not todo:
        return []
    set_torch_threads(job)
    extractor = extractor or Extractor(job, store)
    bar = _bar(len(todo), progress)
    samples, t0 = 0, time.perf_counter()

    def record(r: UnitResult) -> None:
        nonlocal samples
        results[r.unit] = r
        samples += r.samples
        _tick(bar, r, samples, t0)

    while todo:
        busy = _one_pass(job, store, extractor, todo, record)
        todo = [u for u in busy if not store.is_committed(u.id)]
        for u in busy:
            if store.is_committed(u.id):
                record(UnitResult(u.id, "skipped"))
        if todo:
            time.sleep(min(2.0, job.lease_timeout_s / 4))
    if bar is not None:
        bar.close()
    return list(results.values())


def _one_pass(job, store, extractor, todo: list[UnitSpec], record) -> list[UnitSpec]:
    """Go through `todo` once, pipelined: while unit k encodes here, the I/O thread decodes unit
    k+1 and writes (then commits) unit k's chunks. Returns the units other workers held."""
    busy: list[UnitSpec] = []
    by_id = {u.id: u for u in todo}
    queue = iter(todo)

    def next_claim() -> _Claimed | None:
        # the next unit this worker gets; busy ones set aside, committed ones recorded
        for unit in queue:
            c = _claim(job, store, extractor, unit)
            if isinstance(c, _Claimed):
                return c
            busy.append(unit) if c.status == "busy" else record(c)
        return None

    def settle(f: Future | None) -> None:
        if f is not None:
            r = f.result()
            busy.append(by_id[r.unit]) if r.status == "busy" else record(r)

    committing: Future | None = None  # the previous unit's commit, running on the I/O thread
    upcoming = next_claim()
    while upcoming is not None:
        current = upcoming
        upcoming = next_claim()  # claim the next unit; it decodes while this one encodes
        finishing = _extract(job, store, extractor, current)
        settle(committing)
        committing = finishing
    settle(committing)
    return busy


def _bar(total: int, progress: bool):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="unit", desc="extract", dynamic_ncols=True)


def _tick(bar, r: UnitResult, samples: int, t0: float) -> None:
    if bar is None:
        return
    bar.update(1)
    bar.set_postfix(windows_per_s=f"{samples / max(1e-9, time.perf_counter() - t0):.1f}", last=r.status)


# -- several processes / Dask -----------------------------------------------------------------

# One Extractor per worker process, built by the pool initializer or the Dask worker plugin the
# first time a unit runs there: models load once per worker, not once per task.
_WORKER: dict[str, tuple[CacheStore, Extractor]] = {}


def _worker_state(job: ExtractJob) -> tuple[CacheStore, Extractor]:
    key = job.key()
    if key not in _WORKER:
        set_torch_threads(job)  # Dask workers too (their nanny would leave 1 via OMP_NUM_THREADS)
        store = CacheStore.open(job.out, lease_timeout_s=job.lease_timeout_s)
        _WORKER[key] = (store, Extractor(job, store))
    return _WORKER[key]


def _init_process(job_json: str) -> None:
    _exit_with_parent()
    _worker_state(ExtractJob.model_validate_json(job_json))  # threads set, models loaded once


def _exit_with_parent(every_s: float = 1.0) -> None:
    """A pool worker whose parent died (SIGKILL of `extract`) exits instead of running on: a
    daemon thread checks the parent pid. Its held lease is then taken over at once (dead pid)."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every_s)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def unit_task(job_json: str, unit_json: str) -> dict[str, Any]:
    """A picklable task: run one unit in this worker (its models loaded once). Returns a dict."""
    job = ExtractJob.model_validate_json(job_json)
    store, extractor = _worker_state(job)
    r = run_unit(job, store, extractor, UnitSpec.model_validate_json(unit_json))
    return r.__dict__


def _collect(results_iter, total: int, progress: bool) -> list[UnitResult]:
    bar = _bar(total, progress)
    out, samples, t0 = [], 0, time.perf_counter()
    for d in results_iter:
        r = UnitResult(**d)
        out.append(r)
        samples += r.samples
        _tick(bar, r, samples, t0)
    if bar is not None:
        bar.close()
    return out


# A unit whose worker process died (SIGKILL, out of memory) this many times is marked failed.
WORKER_DEATHS_PER_UNIT = 2


def run_workers(job: ExtractJob, store: CacheStore, workers: int, progress: bool = True) -> list[UnitResult]:
    """`--workers N`: N local processes (spawned), each loading the models once.

    A worker that dies takes only its own unit down: the pool is rebuilt for the units left, and
    a unit that was being extracted in WORKER_DEATHS_PER_UNIT deaths is marked failed.
    """
    results: list[UnitResult] = []
    deaths: dict[str, int] = {}
    while todo := [u for u in pending_units(store) if u.id not in {r.unit for r in results}]:
        broken: list[str] = []
        results += _collect(_pool_results(job, todo, workers, broken), len(todo), progress)
        if not broken:
            break
        held_by_dead = {u.id for u in todo if (info := store.ledger.lease_info(u.id)) and info["stale"]}
        for unit in held_by_dead:
            deaths[unit] = deaths.get(unit, 0) + 1
            if deaths[unit] >= WORKER_DEATHS_PER_UNIT:
                reason = (f"unit {unit}: its worker process died {deaths[unit]} times while extracting it "
                          f"(killed, or out of memory?): {broken[0]}")  # fmt: skip
                store.ledger.mark_failed(unit, reason)
                results.append(UnitResult(unit, "failed", reason=reason))
        if not held_by_dead:  # died between units: nothing to blame, but never loop for ever
            deaths["(pool)"] = deaths.get("(pool)", 0) + 1
            if deaths["(pool)"] >= WORKER_DEATHS_PER_UNIT:
                raise UserError(f"extract: worker processes keep dying ({broken[0]}); see the system log")
    return _finish_busy(job, store, results, progress)


def _pool_results(job: ExtractJob, todo: list[UnitSpec], workers: int, broken: list):
    """Yield each unit's result dict from a fresh pool; stop, noting why in `broken`, if a worker
    process dies (the pool is unusable then)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    job_json = job.model_dump_json()
    with ProcessPoolExecutor(
        workers, mp_context=mp.get_context("spawn"), initializer=_init_process, initargs=(job_json,)
    ) as pool:
        futures = [pool.submit(unit_task, job_json, u.model_dump_json()) for u in todo]
        for future in as_completed(futures):
            try:
                yield future.result()
            except BrokenProcessPool as err:
                broken.append(str(err) or "a worker process died")
                return


def run_dask(job: ExtractJob, store: CacheStore, scheduler: Any, progress: bool = True) -> list[UnitResult]:
    """`--scheduler tcp://HOST:PORT` (or a `distributed.Client`): `client.map` over the units."""
    from distributed import Client, as_completed

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        todo = pending_units(store)
        job_json = job.model_dump_json()
        futures = client.map(
            unit_task, [job_json] * len(todo), [u.model_dump_json() for u in todo], pure=False
        )
        results = _collect((f.result() for f in as_completed(futures)), len(todo), progress)
    finally:
        if client is not scheduler:
            client.close()
    return _finish_busy(job, store, results, progress)


def _finish_busy(
    job: ExtractJob, store: CacheStore, results: list[UnitResult], progress: bool
) -> list[UnitResult]:
    """Units that were held by some other process: wait for them here (or take them over)."""
    busy = [r for r in results if r.status == "busy"]
    if not busy:
        return results
    rest = run_local(job, store, progress=progress)
    by_id = {r.unit: r for r in results if r.status != "busy"} | {r.unit: r for r in rest}
    return list(by_id.values())


def summarize(store: CacheStore, results: list[UnitResult], wall_s: float = 0.0) -> tuple[str, int]:
    """(summary text, number of failed units). wall_s: how long the driver ran (units overlap in
    time, so their own seconds do not add up to it)."""
    counts: dict[str, int] = {}
    for r in results:
        counts[r.status] = counts.get(r.status, 0) + 1
    failed = [r for r in results if r.status == "failed"]
    done = [r for r in results if r.status == "done"]
    enc = sum(r.encode_s for r in done)
    committed = sum(1 for u in store.units() if store.ledger.is_done(u.id))
    lines = [
        f"{store.path}: {counts.get('done', 0)} units extracted now, {len(failed)} failed; "
        f"{committed} of {len(store.units())} units committed in the store"
        + (
            f"; {sum(r.samples for r in done)} windows in {wall_s:.1f} s "
            f"({enc / wall_s:.0%} of it inside the encoder and VLM forwards, summed over workers)"
            if done and wall_s > 0
            else ""
        )
    ]
    lines += [f"  FAILED {r.reason}" for r in failed]
    return "\n".join(lines), len(failed)
