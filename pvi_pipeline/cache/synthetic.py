"""Synthetic caches: a real store filled with seeded random features, for tests and benchmarks
of the store, ledger and loader without encoders (the bytes go through the same writer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pvi_pipeline.cache.store import CacheStore, feature_spec_for
from pvi_pipeline.schemas.cache import (
    ENV_STATE_FEATURE,
    NEW_STORE_CHECKSUM,
    NEW_STORE_SHARD_SAMPLES,
    SCALE_STORAGE,
    CacheLayout,
    Checksum,
    DatasetRef,
    UnitSpec,
)
from pvi_pipeline.schemas.keys import ACTION_DIM, ACTION_HORIZON, STATE_DIM


def synthetic_layout(
    aux: dict[str, tuple[tuple[int, int], str]] | None = None,
    vlm: tuple[tuple[int, int], str] = ((8, 16), "float32"),
    num_episodes: int = 4,
    identity: str = "synthetic",
    compress: bool = False,
    env_state_dim: int = 0,
    checksum: Checksum = NEW_STORE_CHECKSUM,
    shard_samples: int = NEW_STORE_SHARD_SAMPLES,
    storage: str = "",
) -> CacheLayout:
    """aux: encoder name -> ((N, d_E), logical dtype); vlm: ((S, D), logical dtype);
    env_state_dim > 0 adds the optional `environment_state` [E] array; checksum "none": the
    codec chain of stores made before chunk checksums; shard_samples 0: one chunk file per sample
    (stores made before shards); storage: `extract --storage` (e.g. "int8", "vjepa2=int4")."""
    aux = aux if aux is not None else {"vjepa2": ((12, 8), "bfloat16")}
    features = {n: feature_spec_for(n, shape, dt, "encoder") for n, (shape, dt) in aux.items()}
    (s, d), vdt = vlm
    features["vl_embs"] = feature_spec_for("vl_embs", (s, d), vdt, "vlm")
    small = {
        "state": ((STATE_DIM,), "float32"),
        "action": ((ACTION_HORIZON, ACTION_DIM), "float32"),
        "action_mask": ((ACTION_HORIZON,), "bool"),
        "vl_mask": ((s,), "bool"),
        "episode_index": ((), "int64"),
        "frame_index": ((), "int64"),
        "task_index": ((), "int64"),
    }
    if env_state_dim:
        small[ENV_STATE_FEATURE] = ((env_state_dim,), "float32")
    for n, (shape, dt) in small.items():
        features[n] = feature_spec_for(n, shape, dt, "data")
    if storage:
        from pvi_pipeline.cache.quantize import apply_storage, parse_storage_option

        features = apply_storage(features, parse_storage_option(storage))
    return CacheLayout(
        datasets=[
            DatasetRef(
                root="synthetic", identity=identity, fps=50.0, num_episodes=num_episodes, tasks={0: "t"}
            )
        ],
        encoders={n: {"name": n, "identity": f"synthetic-{n}"} for n in aux},
        vlm={"name": "vlm", "identity": "synthetic-vlm"},
        window={"num_frames": 2, "sample_fps": 4.0, "action_horizon": ACTION_HORIZON},
        compress=compress,
        checksum=checksum,
        shard_samples=shard_samples,
        features=features,
    )


def synthetic_units(num_episodes: int, lengths: list[int] | None = None) -> list[UnitSpec]:
    lengths = lengths or [5 + 3 * i for i in range(num_episodes)]
    return [
        UnitSpec(id=f"00_{e:06d}", dataset_index=0, episode_index=e, num_frames=n, num_samples=n)
        for e, n in enumerate(lengths)
    ]


def synthetic_arrays(layout: CacheLayout, unit: UnitSpec, seed: int = 0) -> dict[str, np.ndarray]:
    """Deterministic per-unit arrays in the stored dtypes (bf16 features as uint16 bits;
    quantized features drawn as their encoder's values, then quantized)."""
    import torch

    from pvi_pipeline.cache.quantize import encode_arrays

    rng = np.random.default_rng([seed, unit.dataset_index, unit.episode_index])
    n = unit.num_samples
    out: dict[str, np.ndarray] = {}
    for name, spec in layout.features.items():
        if spec.source != "data" and spec.storage != SCALE_STORAGE:
            x = rng.standard_normal((n, *spec.tensor_shape)).astype(np.float32) * 3
            if spec.tensor_dtype == "bfloat16":
                out[name] = torch.from_numpy(x).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)
            else:
                out[name] = x.astype(spec.tensor_dtype)
    out["state"] = rng.uniform(-2, 2, (n, STATE_DIM)).astype(np.float32)
    out["action"] = rng.uniform(-2, 2, (n, ACTION_HORIZON, ACTION_DIM)).astype(np.float32)
    out["action_mask"] = np.arange(ACTION_HORIZON)[None, :] < (n - np.arange(n))[:, None]
    out["vl_mask"] = np.ones((n, layout.features["vl_mask"].shape[0]), dtype=bool)
    out["episode_index"] = np.full(n, unit.episode_index, dtype=np.int64)
    out["frame_index"] = np.arange(n, dtype=np.int64)
    out["task_index"] = np.zeros(n, dtype=np.int64)
    if ENV_STATE_FEATURE in layout.features:  # drawn last: the other arrays stay as they were
        out[ENV_STATE_FEATURE] = rng.uniform(-1, 3, (n, *layout.features[ENV_STATE_FEATURE].shape))
        out[ENV_STATE_FEATURE] = out[ENV_STATE_FEATURE].astype(np.float32)
    return encode_arrays(layout.features, out)


def make_synthetic_store(
    path: str | Path, num_episodes: int = 4, seed: int = 0, lengths: list[int] | None = None, **layout_kw
) -> CacheStore:
    """Create and fill a complete store (every unit committed, manifest built)."""
    layout = synthetic_layout(num_episodes=num_episodes, **layout_kw)
    units = synthetic_units(num_episodes, lengths)
    stats = {
        "state": {"min": [-2.0] * STATE_DIM, "max": [2.0] * STATE_DIM},
        "action": {"min": [-2.0] * ACTION_DIM, "max": [2.0] * ACTION_DIM},
    }
    env = layout.features.get(ENV_STATE_FEATURE)
    if env is not None:
        stats[ENV_STATE_FEATURE] = {"min": [-1.0] * env.shape[0], "max": [3.0] * env.shape[0]}
    store = CacheStore.create(path, layout, stats, units)
    for u in units:
        store.write_unit(u, synthetic_arrays(layout, u, seed))
    store.rebuild_manifest()
    return store
