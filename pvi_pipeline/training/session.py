"""One `train` invocation: check everything, prepare the run dir, build, train, summarize.

Order matters: every check that can fail (run dir state, caches, aux encoders, base and its
fingerprint) runs before the process group, the model or the loader threads are created.
"""

from __future__ import annotations

import random
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.run import AUX_METHODS, BaseRef, CacheRef, RunRecord, TrainConfig
from pvi_pipeline.training import distributed
from pvi_pipeline.training.checkpoint import last_checkpoint, require_checkpoint
from pvi_pipeline.training.factory import (
    load_groot_head,
    load_state_strict,
    make_head,
    make_head_config,
    make_policy,
    weights_identity,
)
from pvi_pipeline.training.loop import LoopResult, train_loop
from pvi_pipeline.training.run import CONFIG_FILE, read_record, write_record

# Fields a resumed run must share with the stored config (the rest cannot change the result).
_RESUME_FREE = {"out"}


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
        if s.manifest().num_rows == 0:
            raise UserError(
                f"{s.path}: the cache has no committed samples (empty manifest.parquet); "
                f"finish `pvi-pipeline extract` first (see `pvi-pipeline status {s.path}`)"
            )
    return stores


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
    if init.suffix == ".safetensors":
        if not init.is_file():
            raise UserError(f"--init {init}: file not found")
        # An N1.5 action head reads 2048-d Eagle 2.5 embeddings (reference §2.3).
        if vlm_width != 2048:
            raise UserError(
                f"--init {init}: an N1.5 action head reads 2048-d Eagle 2.5 VLM embeddings, but the cache's "
                f"VLM embeddings are {vlm_width}-d; extract with the N1.5 backbone"
            )
        head_cfg = make_head_config("groot-n1.5", vlm_width, cfg.dropout)
        head = make_head(head_cfg)
        tensors = load_groot_head(init, head)
        ref = BaseRef(kind="groot", path=str(init.resolve()), identity=weights_identity(tensors))
        return ref, head_cfg, tensors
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


def prepare(cfg: TrainConfig, world_size: int = 1) -> Prepared:
    """All checks and the resolved record; touches nothing on disk."""
    stores = _open_caches(cfg)
    first = stores[0]
    aux = _resolve_aux(cfg, stores)
    vlm_width = int(first.features["vl_embs"][0][-1])  # [S, D]
    head_cfg = make_head_config(cfg.preset, vlm_width, cfg.dropout)
    base_ref, head_cfg, base_tensors = _resolve_base(cfg, first.vlm, vlm_width, first.window, head_cfg)
    if cfg.batch_size % world_size:
        raise UserError(f"--batch-size {cfg.batch_size} does not split over {world_size} ranks evenly")
    record = RunRecord(
        train=cfg,
        head=head_cfg,
        aux=aux,
        aux_dims={a: int(first.features[a][0][-1]) for a in aux},  # [N, d_E]
        caches=[CacheRef(path=str(Path(s.path).resolve()), fingerprint=s.fingerprint) for s in stores],
        base=base_ref,
        vlm=first.vlm,
        encoders={a: first.encoders[a] for a in aux},
        window=first.window,
        stats=first.stats,
        world_size=world_size,
    )
    return Prepared(record, base_tensors)


def check_run_dir(out: Path, resume: bool, overwrite: bool) -> None:
    if resume and overwrite:
        raise UserError(
            "--resume and --overwrite are exclusive: resume continues a run, overwrite deletes it"
        )
    exists = out.exists() and any(out.iterdir())
    if resume and not (out / CONFIG_FILE).is_file():
        raise UserError(f"{out}: nothing to resume (no {CONFIG_FILE}); drop --resume to start the run")
    if exists and not (resume or overwrite):
        raise UserError(
            f"{out}: run directory exists; pass --resume to continue it or --overwrite to start it again"
        )


def _check_resume_config(out: Path, cfg: TrainConfig, record: RunRecord) -> None:
    stored = read_record(out)
    a = stored.train.model_dump(mode="json")
    b = cfg.model_dump(mode="json")
    diff = [k for k in a if k not in _RESUME_FREE and a[k] != b[k]]
    if diff:
        details = ", ".join(f"{k}: run {a[k]!r} vs now {b[k]!r}" for k in diff)
        raise UserError(
            f"{out}/{CONFIG_FILE}: --resume with other settings ({details}); use the run's settings"
        )
    if [c.fingerprint for c in stored.caches] != [c.fingerprint for c in record.caches]:
        raise UserError(f"{out}: the caches changed since the run started (fingerprints differ)")
    if stored.world_size != record.world_size:
        raise UserError(
            f"{out}: the run used {stored.world_size} data-parallel ranks, this resume has {record.world_size}; "
            "an exact resume needs the same --nproc-per-node"
        )


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    device: str | None = None,
    stop_after: int | None = None,
    progress: bool = True,
) -> LoopResult:
    """Train (or resume) the run `cfg.out`. Rank, world size and device are read here, once."""
    out = Path(cfg.out)
    check_run_dir(out, resume, overwrite)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    world = int(__import__("os").environ.get("WORLD_SIZE", "1"))
    prepared = prepare(cfg, world_size=world)
    record = prepared.record
    if resume:
        _check_resume_config(out, cfg, record)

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
        distributed.barrier(info)
        if resume:
            resume_from = last_checkpoint(out / "checkpoints")  # None: killed before the first one

        # Same seed on every rank for the weights; per-rank streams for dropout and noise after.
        seed_everything(cfg.seed)
        head = make_head(record.head)
        if prepared.base_tensors is not None:
            load_state_strict(head, prepared.base_tensors, cfg.init)
        policy, trainable = make_policy(
            cfg.method, head, record.aux_dims, cfg.zero_init, cfg.freeze_projector
        )
        policy.to(dev)
        seed_everything(cfg.seed + 1_000_003 * info.rank)

        from pvi_pipeline.cache import CacheLoader

        loader = CacheLoader(
            cfg.caches,
            aux=record.aux,
            batch_size=cfg.batch_size // info.world_size,
            seed=cfg.seed,
            rank=info.rank,
            world_size=info.world_size,
            weights=cfg.task_weights,
        )
        if cfg.method == "base":
            save = lambda: head.state_dict()  # noqa: E731  (a base checkpoint is a whole head)
        else:
            save = lambda: {n: p.detach() for n, p in trainable}  # noqa: E731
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
                policy,
                trainable,
                loader,
                cfg,
                out,
                dist_info=info,
                device=dev,
                save_weights=save,
                checkpoint_metadata=metadata,
                resume_from=resume_from,
                stop_after=stop_after,
                progress=progress,
            )
        finally:
            loader.close()
        return result
    finally:
        distributed.shutdown_distributed(info)
