"""One `train` invocation: check everything, prepare the run dir, build, train, summarize.

Order matters: every check that can fail (device, run dir state, caches, aux encoders, batch
size, base and its fingerprint, the committed sample set on a resume) runs before the process
group, the model or the loader threads are created, and before anything is written.
"""

from __future__ import annotations

import os
import random
import shutil
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pvi_pipeline.errors import UserError, check_device
from pvi_pipeline.leases import OwnerLock
from pvi_pipeline.paths import check_out_folder
from pvi_pipeline.schemas.cache import ENV_STATE_FEATURE, VLM_FEATURE
from pvi_pipeline.schemas.run import AUX_METHODS, MAX_BATCH_SIZE, BaseRef, CacheRef, RunRecord, TrainConfig
from pvi_pipeline.training import distributed
from pvi_pipeline.training.checkpoint import (
    has_training_state,
    last_checkpoint,
    newest_resumable,
    require_checkpoint,
)
from pvi_pipeline.training.factory import (
    aux_token_grid,
    head_config_to_dict,
    load_groot_head,
    load_state_strict,
    make_head,
    make_head_config,
    make_policy,
    record_aux_grids,
    weights_identity,
)
from pvi_pipeline.training.failure import clear_failure
from pvi_pipeline.training.loop import LoopResult, train_loop
from pvi_pipeline.training.run import CONFIG_FILE, read_record, write_record

# Fields a resumed run need not repeat: `out` names the run; `torch_threads` is taken from the
# record (and checked apart) so that a resume without --threads still uses the run's count; `log`
# only adds event files beside metrics.jsonl.
_RESUME_FREE = {"out", "torch_threads", "log"}


@dataclass
class Prepared:
    record: RunRecord
    base_tensors: dict[str, torch.Tensor] | None  # weights of the base head (fine-tunes)


def vlm_key(vlm: dict) -> str:
    """What identifies a VLM's embeddings: its identity hash, or (weights unknown) its whole spec."""
    import hashlib
    import json

    if vlm.get("identity"):
        return str(vlm["identity"])
    spec = {k: v for k, v in vlm.items() if k != "checkpoint"}
    return "spec-" + hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()[:16]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _open_caches(cfg: TrainConfig):
    from pvi_pipeline.cache import CacheStore

    stores = [CacheStore.open(p) for p in cfg.caches]
    first = stores[0]
    for s in stores[1:]:
        if vlm_key(s.vlm) != vlm_key(first.vlm):
            raise UserError(
                f"{s.path}: VLM {s.vlm.get('preset') or s.vlm.get('checkpoint')} differs from {first.path}'s; "
                "caches trained together must share the VLM"
            )
        if s.window != first.window:
            raise UserError(f"{s.path}: window spec {s.window} differs from {first.path}'s {first.window}")
    for s in stores:
        _require_vlm_tokens(s)
        if s.manifest().num_rows == 0:
            raise UserError(
                f"{s.path}: the cache has no committed samples (empty manifest.parquet); "
                f"finish `pvi-pipeline extract` first (see `pvi-pipeline status {s.path}`)"
            )
        _warn_incomplete(s)
    return stores


def _require_vlm_tokens(store) -> None:
    """Every method's action head cross-attends to the VLM's tokens: a cache without them
    (extract --vlm none) can feed probes, not training."""
    if VLM_FEATURE not in store.features:
        raise UserError(
            f"{store.path}: the cache holds no VLM token embeddings ('{VLM_FEATURE}'; extracted with "
            "--vlm none), and the action head of every method reads them; re-extract it with a VLM "
            "(e.g. `pvi-pipeline extract ... --vlm vlm-tiny`) into another --out"
        )


def committed_sample_set(store) -> tuple[int, int, str]:
    """(samples, units, digest) of the cache's committed samples, from its manifest (what the
    loader reads): the digest is a sha256 over the sorted (unit, sample count) pairs."""
    import hashlib
    from collections import Counter

    counts = Counter(store.manifest().column("unit").to_pylist())
    text = "\n".join(f"{unit}\t{n}" for unit, n in sorted(counts.items()))
    return sum(counts.values()), len(counts), "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def cache_ref(store) -> CacheRef:
    samples, units, digest = committed_sample_set(store)
    return CacheRef(
        path=str(Path(store.path).resolve()),
        fingerprint=store.fingerprint,
        samples=samples,
        units=units,
        sample_set=digest,
    )


def _check_batch_size(cfg: TrainConfig, caches: list[CacheRef], world_size: int) -> None:
    """The global batch fits the training set (and a sane bound), and splits over the ranks."""
    samples = sum(c.samples or 0 for c in caches)
    top = min(samples, MAX_BATCH_SIZE)
    if cfg.batch_size > top:
        where = f"the {samples} committed samples of {', '.join(c.path for c in caches)}"
        bound = where if samples <= MAX_BATCH_SIZE else f"the upper bound {MAX_BATCH_SIZE}"
        raise UserError(f"--batch-size {cfg.batch_size} is out of range [1, {top}] (at most {bound})")
    if cfg.batch_size % world_size:
        raise UserError(f"--batch-size {cfg.batch_size} does not split over {world_size} ranks evenly")


def _warn_incomplete(store) -> None:
    """Training on a cache that misses episodes is allowed, but never silent."""
    import sys

    units = store.units()
    missing = [u.id for u in units if not store.is_committed(u.id)]
    if not missing:
        return
    failed = store.ledger.failed()
    first = f"; first failure: {failed[missing[0]]['reason']}" if missing[0] in failed else ""
    print(
        f"warning: {store.path}: {len(missing)} of {len(units)} episodes are not in the cache "
        f"({sum(m in failed for m in missing)} failed extraction, the rest not extracted yet){first}; "
        f"training on the other {len(units) - len(missing)} (`pvi-pipeline status {store.path}` lists them)",
        file=sys.stderr,
    )


def _resolve_aux(cfg: TrainConfig, stores) -> list[str]:
    if cfg.method not in AUX_METHODS:
        return []
    for s in stores:
        have = sorted(s.encoders)
        missing = [a for a in cfg.aux if a not in s.encoders]
        if missing:
            raise UserError(
                f"{s.path}: method {cfg.method} asks for encoder feature(s) {missing} (--aux), but the cache "
                f"holds {have or 'no encoder features'}; re-extract with that encoder or pick --aux among {have}"
            )
        if not have:
            raise UserError(
                f"{s.path}: method {cfg.method} needs auxiliary encoder features, but the cache has none; "
                "extract with --encoder vjepa2-tiny (or another encoder)"
            )
    return list(cfg.aux) if cfg.aux else sorted(stores[0].encoders)


def _resolve_base(cfg: TrainConfig, vlm: dict, vlm_width: int, window: dict, head_cfg: dict):
    """(BaseRef, head config to use, base tensors or None) for cfg.init, checked against the cache."""
    if cfg.method == "base":
        return BaseRef(kind="scratch"), head_cfg, None
    init = Path(cfg.init)
    if init.suffix == ".safetensors" or is_groot_folder(init):
        return _resolve_groot_base(init, cfg, vlm_width, window)
    ckpt = require_checkpoint(init)
    base_dir = ckpt.path.parent.parent
    base = read_record(base_dir)
    if base.train.method != "base":
        raise UserError(
            f"--init {init}: run {base_dir} is a '{base.train.method}' fine-tune; --init takes a 'base' run "
            "or an N1.5 action-head .safetensors"
        )
    if vlm_key(base.vlm) != vlm_key(vlm):
        raise UserError(
            f"--init {init}: the base was trained on VLM embeddings of {base.vlm.get('preset') or base.vlm.get('checkpoint')} "
            f"(VLM {vlm_key(base.vlm)[:21]}, caches {[c.fingerprint for c in base.caches]}), "
            f"but --cache holds embeddings of {vlm.get('preset') or vlm.get('checkpoint')} "
            f"(VLM {vlm_key(vlm)[:21]}); fine-tune on a cache extracted with the base's VLM"
        )
    if base.window.get("action_horizon") != window.get("action_horizon"):
        raise UserError(
            f"--init {init}: base predicts {base.window.get('action_horizon')}-step chunks, the cache has "
            f"{window.get('action_horizon')}"
        )
    tensors = ckpt.load_weights("cpu")
    ref = BaseRef(
        kind="run",
        path=str(base_dir.resolve()),
        checkpoint_step=ckpt.step,
        identity=weights_identity(tensors),
        fingerprints=[c.fingerprint for c in base.caches],
        vlm_identity=vlm_key(base.vlm),
    )
    return ref, base.head, tensors  # architecture comes from the base (nanoGPT's model_args)


def is_groot_folder(path: Path) -> bool:
    """An HF GR00T checkpoint folder (config.json + *.safetensors), not one of our runs/checkpoints."""
    return (
        path.is_dir()
        and not (path / "checkpoints").is_dir()
        and (path / "config.json").is_file()
        and any(path.glob("*.safetensors"))
        and not has_training_state(path)
    )


def groot_head_config(init: Path, dropout: float | None) -> tuple[dict, Path | None]:
    """The head config of N1.5 action-head weights at `init`, and the config.json it came from.

    A GR00T folder, or a .safetensors file with a GR00T `config.json` beside it, gives the
    dimensions in its `action_head_cfg` (this is how reduced-size heads are described). A lone
    .safetensors is the real N1.5 head: the `groot-n1.5` preset.
    """
    import json

    from pvi_pipeline.models.config import ActionHeadConfig

    overrides = {} if dropout is None else {"dropout": dropout, "vl_dropout": dropout}
    config_file = init / "config.json" if init.is_dir() else init.with_name("config.json")
    if not config_file.is_file():
        return make_head_config("groot-n1.5", 2048, dropout), None
    try:
        config = json.loads(config_file.read_text())
    except json.JSONDecodeError as err:
        raise UserError(f"{config_file}: not valid JSON ({err})") from err
    if not isinstance(config, dict) or not isinstance(config.get("action_head_cfg"), dict):
        raise UserError(
            f"{config_file}: beside --init {init} but has no `action_head_cfg` (a GR00T N1.5 config.json has "
            "one); move the .safetensors away from it to load the full-size N1.5 head"
        )
    try:
        head = ActionHeadConfig.from_groot_config(config, **overrides)
    except (TypeError, ValueError) as err:
        raise UserError(f"{config_file}: action_head_cfg does not describe an action head: {err}") from err
    return head_config_to_dict(head), config_file


def _resolve_groot_base(init: Path, cfg: TrainConfig, vlm_width: int, window: dict):
    if not init.exists():
        raise UserError(f"--init {init}: file not found")
    head_cfg, config_file = groot_head_config(init, cfg.dropout)
    source = f"{config_file}" if config_file else "the groot-n1.5 preset (no config.json beside it)"
    if head_cfg["backbone_embedding_dim"] != vlm_width:
        raise UserError(
            f"--init {init}: the action head reads {head_cfg['backbone_embedding_dim']}-d VLM embeddings "
            f"(from {source}), but the cache's VLM embeddings are {vlm_width}-d; an N1.5 head needs the "
            "Eagle 2.5 backbone's 2048-d embeddings (extract with the N1.5 VLM)"
        )
    if head_cfg["action_horizon"] != window.get("action_horizon"):
        raise UserError(
            f"--init {init}: the head predicts {head_cfg['action_horizon']}-step chunks (from {source}), "
            f"the cache has {window.get('action_horizon')}"
        )
    head = make_head(head_cfg)
    try:
        tensors = load_groot_head(init, head)
    except UserError as err:
        hint = (
            ""
            if config_file
            else ("; a reduced-size head needs a GR00T config.json (with action_head_cfg) beside the file")
        )
        raise UserError(f"{err}{hint}") from err
    ref = BaseRef(kind="groot", path=str(init.resolve()), identity=weights_identity(tensors))
    return ref, head_cfg, tensors


def _cache_env_state(stores, head_cfg: dict, why: str = "low-dim mode (--env-state)") -> int:
    """E of the caches' environment_state, checked to fit the head's padded state vector."""
    from pvi_pipeline.cache.loader import check_env_state

    env_dim = check_env_state(stores, why)
    state_dim, limit = int(head_cfg["state_dim"]), int(head_cfg["max_state_dim"])
    if state_dim + env_dim > limit:
        raise UserError(
            f"{stores[0].path}: robot state ({state_dim}) + '{ENV_STATE_FEATURE}' ({env_dim}) = "
            f"{state_dim + env_dim} inputs, more than the action head's max_state_dim {limit} "
            "(they share its padded state vector); record fewer objects"
        )
    return env_dim


def _resolve_env_state(cfg: TrainConfig, stores, base: BaseRef, head_cfg: dict) -> dict:
    """The head config with the low-dim mode settled. A base run sets it with --env-state; a
    fine-tune of a base run reads what its base read; N1.5 weights take it from --env-state (it
    adds no parameter)."""
    if base.kind in ("scratch", "groot"):
        env_dim = _cache_env_state(stores, head_cfg) if cfg.env_state else 0
        why = "--estimate-env-state (its training target)"
        estimate = _cache_env_state(stores, head_cfg, why) if cfg.estimate_env_state else 0
        estimator = {"env_estimator": cfg.env_estimator} if estimate else {}
        return head_cfg | {"env_state_dim": env_dim, "env_state_estimate": estimate} | estimator
    base_dim = int(head_cfg.get("env_state_dim", 0))
    if cfg.env_state and not base_dim:
        raise UserError(
            f"--env-state: base run {base.path} was trained without environment_state, and a fine-tune "
            "reads what its base read; train the base with --env-state"
        )
    estimate = int(head_cfg.get("env_state_estimate", 0))
    if estimate:  # the estimate keeps training against the cached value
        why = f"base run {base.path} (estimates environment_state, inherited by its fine-tunes)"
        if _cache_env_state(stores, head_cfg, why) != estimate:
            raise UserError(
                f"{stores[0].path}: '{ENV_STATE_FEATURE}' has another width than the {estimate} dims "
                f"base run {base.path} estimates; fine-tune on caches of the same task objects"
            )
    if base_dim:
        why = f"base run {base.path} (trained in low-dim mode, inherited by its fine-tunes)"
        env_dim = _cache_env_state(stores, head_cfg, why)
        if env_dim != base_dim:
            raise UserError(
                f"{stores[0].path}: '{ENV_STATE_FEATURE}' has {env_dim} dims, base run {base.path} "
                f"was trained on {base_dim}; fine-tune on caches of the same task objects"
            )
    return head_cfg


def _aux_grids(stores, aux: list[str]) -> dict[str, list[int]]:
    """--aux-positions: [views, time slots, rows, cols] of each aux feature's cached tokens, from
    the cache's encoder spec, window frames and feature shape; every cache must give the same."""
    grids: dict[str, list[int]] = {}
    for s in stores:
        frames = int(s.window["num_frames"])
        for a in aux:
            grid = aux_token_grid(s.encoders[a], frames, int(s.features[a][0][0]), where=f"{s.path}: '{a}'")
            if grids.setdefault(a, grid) != grid:
                raise UserError(
                    f"{s.path}: '{a}' tokens form the grid [views, time, rows, cols] = {grid}, but "
                    f"{stores[0].path}'s form {grids[a]}; --aux-positions needs one layout in every cache"
                )
    return grids


def prepare(cfg: TrainConfig, world_size: int = 1) -> Prepared:
    """All checks and the resolved record; touches nothing on disk."""
    stores = _open_caches(cfg)
    first = stores[0]
    aux = _resolve_aux(cfg, stores)
    vl_tokens, vlm_width = (int(n) for n in first.features[VLM_FEATURE][0])  # [S, D]
    head_cfg = make_head_config(
        cfg.preset, vlm_width, cfg.dropout, vl_positions=vl_tokens if cfg.vl_positions else 0
    )
    base_ref, head_cfg, base_tensors = _resolve_base(cfg, first.vlm, vlm_width, first.window, head_cfg)
    head_cfg = _resolve_env_state(cfg, stores, base_ref, head_cfg)
    # The run keeps the stats of what it reads: environment_state only in low-dim mode.
    low_dim = bool(head_cfg.get("env_state_dim", 0))
    stats = {k: v for k, v in first.stats.items() if k != ENV_STATE_FEATURE or low_dim}
    caches = [cache_ref(s) for s in stores]
    _check_batch_size(cfg, caches, world_size)
    record = RunRecord(
        train=cfg,
        head=head_cfg,
        aux=aux,
        aux_dims={a: int(first.features[a][0][-1]) for a in aux},  # [N, d_E]
        aux_grids=_aux_grids(stores, aux) if cfg.aux_positions else {},
        caches=caches,
        base=base_ref,
        vlm=first.vlm,
        encoders={a: first.encoders[a] for a in aux},
        storage={
            n: f.storage
            for n, f in first.layout.features.items()
            if f.quantized and (n in aux or n == VLM_FEATURE)
        },
        window=first.window,
        stats=stats,
        world_size=world_size,
    )
    return Prepared(record, base_tensors)


def check_run_dir(out: Path, resume: bool, overwrite: bool) -> None:
    if resume and overwrite:
        raise UserError(
            "--resume and --overwrite are exclusive: resume continues a run, overwrite deletes it"
        )
    is_run = (out / CONFIG_FILE).is_file()
    if resume and not is_run:
        raise UserError(f"{out}: nothing to resume (no {CONFIG_FILE}); drop --resume to start the run")
    if resume or overwrite or not (out.exists() and any(out.iterdir())):
        return
    if not is_run:
        raise UserError(
            f"{out}: the folder is not empty and holds no run (no {CONFIG_FILE}); pick another --out, "
            "or --overwrite deletes its contents and starts the run there"
        )
    raise UserError(
        f"{out}: holds a run ({_progress(out)}); re-run with --resume to continue it, or with "
        "--overwrite to delete it and start over"
    )


def _progress(out: Path) -> str:
    ckpt = last_checkpoint(out / "checkpoints")
    try:
        total = f" of {read_record(out).train.steps}"
    except UserError:
        total = ""
    return f"last checkpoint at step {ckpt.step}{total}" if ckpt else "no checkpoint yet"


def _same_paths(settings: dict) -> dict:
    # A cache or init given relative in one command and absolute in the other is the same run.
    settings["caches"] = [str(Path(c).resolve()) for c in settings["caches"]]
    if settings.get("init") is not None:
        settings["init"] = str(Path(settings["init"]).resolve())
    return settings


def _check_train_config(out: Path, cfg: TrainConfig, stored: RunRecord) -> None:
    a = _same_paths(stored.train.model_dump(mode="json"))
    b = _same_paths(cfg.model_dump(mode="json"))
    diff = [k for k in a if k not in _RESUME_FREE and a[k] != b.get(k)]
    if diff:
        details = ", ".join(f"{k}: run {a[k]!r} vs now {b.get(k)!r}" for k in diff)
        raise UserError(
            f"{out}/{CONFIG_FILE}: --resume with other settings ({details}); use the run's settings"
        )


def _check_resume_record(out: Path, stored: RunRecord, record: RunRecord, accept_cache_change: bool) -> bool:
    """Refuses a resume that would train on other data or ranks; True when the committed sample
    set changed and `accept_cache_change` lets the run go on with it (the record is rewritten)."""
    if [c.fingerprint for c in stored.caches] != [c.fingerprint for c in record.caches]:
        raise UserError(f"{out}: the caches changed since the run started (fingerprints differ)")
    if stored.world_size != record.world_size:
        raise UserError(
            f"{out}: the run used {stored.world_size} data-parallel ranks, this resume has {record.world_size}; "
            "an exact resume needs the same --nproc-per-node"
        )
    changed = [
        (old, new)
        for old, new in zip(stored.caches, record.caches, strict=True)
        if old.sample_set is not None and old.sample_set != new.sample_set
    ]
    if not changed:
        return False
    what = "; ".join(
        f"{new.path}: {old.samples} samples in {old.units} episodes then, {new.samples} in {new.units} now"
        for old, new in changed
    )
    if not accept_cache_change:
        raise UserError(
            f"{out}: the committed samples of the training cache changed since the run started ({what}); "
            "a resume would go on with other data: pass --accept-cache-change to continue on the new set, "
            "or --overwrite to start over on it"
        )
    import sys

    print(f"warning: {out}: continuing on the changed cache (--accept-cache-change): {what}", file=sys.stderr)
    return True


def default_threads() -> int:
    """$OMP_NUM_THREADS if set, else the usable cores split over this node's ranks."""
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1"))))


def resolve_threads(cfg: TrainConfig, stored: RunRecord | None) -> int:
    """The torch CPU thread count of this run.

    Fixed per run and applied by the trainer itself rather than inherited from the process: CPU
    matmul kernels split their sums by thread, so the same step with 1 and with 2 threads can differ
    in the last bit (measured: about 1e-7 in the loss after ~14 steps). A caller that changed the
    process-wide count (`extract` sets cores // workers) or a shell with another $OMP_NUM_THREADS
    must not turn an exact resume into an approximate one, so a resume reuses the recorded count.
    """
    if stored is not None and stored.torch_threads is not None:
        if cfg.torch_threads is not None and cfg.torch_threads != stored.torch_threads:
            raise UserError(
                f"{cfg.out}: --threads {cfg.torch_threads}, but the run trained with {stored.torch_threads} "
                "torch threads; an exact resume needs the same count (drop --threads to use it)"
            )
        return stored.torch_threads
    return cfg.torch_threads or default_threads()


@dataclass
class Built:
    policy: torch.nn.Module
    head: torch.nn.Module
    trainable: list[tuple[str, torch.nn.Parameter]]
    save_weights: Callable[[], dict[str, torch.Tensor]]  # what model.safetensors holds


def build_policy(cfg: TrainConfig, prepared: Prepared, rank: int, device: torch.device) -> Built:
    """The policy to train: head (with the base weights), method, trainable set; seeded.

    Same seed on every rank for the weights; per-rank streams for dropout and noise after.
    """
    record = prepared.record
    seed_everything(cfg.seed)
    head = make_head(record.head)
    if prepared.base_tensors is not None:
        load_state_strict(head, prepared.base_tensors, cfg.init)
    policy, trainable = make_policy(
        cfg.method, head, record.aux_dims, cfg.zero_init, cfg.freeze_projector, record_aux_grids(record)
    )
    policy.to(device)
    seed_everything(cfg.seed + 1_000_003 * rank)
    if cfg.method == "base":
        save = head.state_dict  # a base checkpoint is a whole head
    elif hasattr(policy, "trainable_state_dict"):
        save = policy.trainable_state_dict  # trainable set plus new frozen parts (frozen projector)
    else:
        save = lambda: {n: p.detach() for n, p in trainable}  # noqa: E731
    return Built(policy, head, trainable, save)


def make_loader(
    cfg: TrainConfig,
    record: RunRecord,
    info: distributed.DistInfo,
    background: bool = True,
    dequantize: bool = False,
):
    """This rank's share of each global batch from the caches; assembled on a background thread.
    Quantized features (extract --storage): dequantized by the loader on that thread with
    `dequantize`, else on the training device by `loop.to_device` (for a GPU: a quarter or an
    eighth of the bytes cross to it)."""
    from pvi_pipeline.cache import CacheLoader
    from pvi_pipeline.training.prefetch import BackgroundBatches

    loader = CacheLoader(
        cfg.caches,
        aux=record.aux,
        batch_size=cfg.batch_size // info.world_size,
        seed=cfg.seed,
        rank=info.rank,
        world_size=info.world_size,
        weights=cfg.task_weights,
        env_state=bool(record.head.get("env_state_dim", 0) or record.head.get("env_state_estimate", 0)),
        focus=(*cfg.focus_frames, cfg.focus_repeat) if cfg.focus_frames else None,
        dequantize=dequantize,
    )
    return BackgroundBatches(loader) if background else loader


def sample_locator(caches: list[str]) -> Callable[[int, int], str]:
    """(episode, frame) -> "unit U of CACHE" ("" if no manifest lists it) for the error of a
    non-finite step; the manifests are read on the first call only (after a failure)."""
    where: dict[tuple[int, int], list[str]] = {}

    def locate(episode: int, frame: int) -> str:
        if not where:
            from pvi_pipeline.cache import CacheStore

            for path in caches:
                table = CacheStore.open(path).manifest().to_pydict()
                for unit, e, f in zip(
                    table["unit"], table["episode_index"], table["frame_index"], strict=True
                ):
                    where.setdefault((int(e), int(f)), []).append(f"unit {unit} of {path}")
        return " or ".join(where.get((int(episode), int(frame)), []))

    return locate


def _finished(out: Path, cfg: TrainConfig) -> LoopResult | None:
    """The result of a run whose last checkpoint already reached cfg.steps, else None."""
    ckpt = last_checkpoint(out / "checkpoints")
    if ckpt is None or ckpt.step < cfg.steps:
        return None
    from pvi_pipeline.training.metrics import read_metrics

    rows = [r for r in read_metrics(out) if "loss" in r]
    last_row = rows[-1] if rows else {}
    return LoopResult(
        step=ckpt.step,
        preempted=False,
        last_loss=last_row.get("loss"),
        checkpoint=ckpt,
        data_wait_share=float(last_row.get("data_wait", 0.0)),
        steps_per_s=float(last_row.get("steps_per_s", 0.0)),
        already_complete=True,
    )


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    device: str = "cpu",
    stop_after: int | None = None,
    progress: bool = True,
    accept_cache_change: bool = False,
) -> LoopResult:
    """Train (or resume) the run `cfg.out`. Rank, world size and device are read here, once.

    `--resume` on a run that already reached `cfg.steps` checks the settings and returns at
    once (`already_complete`): re-invoking a finished run is a no-op, not an error. A resume on
    a cache whose committed samples changed is refused unless `accept_cache_change`.
    """
    out = Path(cfg.out)
    # before the lock file: a refusal writes nothing
    device = check_device(device or "cpu", "--device")
    check_out_folder(out, "the run")
    # One writer per run directory: ranks of one torchrun job share rank 0's lock.
    owner = OwnerLock(out, "train run") if int(os.environ.get("RANK", "0")) == 0 else nullcontext()
    with owner:
        return _train_owned(
            cfg,
            out,
            resume=resume,
            overwrite=overwrite,
            device=device,
            stop_after=stop_after,
            progress=progress,
            accept_cache_change=accept_cache_change,
        )


def _train_owned(
    cfg: TrainConfig,
    out: Path,
    *,
    resume: bool,
    overwrite: bool,
    device: str,
    stop_after: int | None,
    progress: bool,
    accept_cache_change: bool,
) -> LoopResult:
    check_run_dir(out, resume, overwrite)
    stored = read_record(out) if resume else None
    if resume:
        _check_train_config(out, cfg, stored)
        done = _finished(out, cfg)
        if done is not None:
            return done
    dev = torch.device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    prepared = prepare(cfg, world_size=world)
    record = prepared.record
    record.torch_threads = resolve_threads(cfg, stored)
    cache_changed = resume and _check_resume_record(out, stored, record, accept_cache_change)

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(record.torch_threads)
    info = distributed.init_distributed(dev)
    if dev.type == "cuda":
        dev = torch.device("cuda", info.local_rank)
        torch.cuda.set_device(dev)
    try:
        resume_from = None
        if info.is_main:
            if overwrite and out.exists():
                shutil.rmtree(out)
            out.mkdir(parents=True, exist_ok=True)
            if not resume:
                write_record(out, record)
            elif cache_changed:  # the run goes on with the new set: the next resume checks against it
                write_record(out, stored.model_copy(update={"caches": record.caches}))
            clear_failure(out)  # this attempt trains again; a new failure records itself
        distributed.barrier(info)
        if resume:
            resume_from = newest_resumable(out / "checkpoints")  # None: killed before the first one

        built = build_policy(cfg, prepared, info.rank, dev)
        loader = make_loader(cfg, record, info, dequantize=dev.type == "cpu")  # GPU: in to_device
        if progress and info.is_main:
            from pvi_pipeline.training.summary import run_summary

            samples = [s.size for s in getattr(loader, "loader", loader).sources]
            resume_step = resume_from.step if resume_from is not None else None
            print(
                run_summary(
                    cfg, record, built.policy, built.trainable, samples, dev, info.world_size, resume_step
                ),
                flush=True,
            )
        metadata = {
            "format": "pvi-pipeline-run",
            "method": cfg.method,
            "base_kind": record.base.kind,
            "base_identity": record.base.identity or "",
            "base_path": record.base.path or "",
            "cache_fingerprints": ",".join(c.fingerprint for c in record.caches),
        }
        try:
            result = train_loop(
                built.policy,
                built.trainable,
                loader,
                cfg,
                out,
                dist_info=info,
                device=dev,
                save_weights=built.save_weights,
                checkpoint_metadata=metadata,
                resume_from=resume_from,
                stop_after=stop_after,
                progress=progress,
                locate_sample=sample_locator(cfg.caches),
            )
        finally:
            loader.close()
        return result
    finally:
        distributed.shutdown_distributed(info)
        torch.set_num_threads(previous_threads)  # the count is this run's, not the caller's
