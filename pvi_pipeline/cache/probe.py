"""Do the cached features carry what a policy needs? A cross-validated linear probe.

    result = probe_cache("cache/demos.zarr", target="box.x")
    print(format_probe(result))

For each cached feature (every encoder and the VLM embeddings) a ridge regression from the
*flattened* tokens of a sample to one low-dimensional target (a field of
`observation.environment_state`, e.g. the cube's x) is fitted and scored on held-out episodes.
A mean-pooled row per feature shows what a pooled readout keeps (token order, and with it
position, is lost there); a `state` row shows what the robot's own joints already tell.

Folds split by episode: frames of one episode share its layout, so a frame-wise split would
score memorization. Ridge runs in its dual form (n samples << d flattened dims), with the
regularization picked per fold on an inner episode split, so the reported R^2 is out of sample.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.cache import ENV_STATE_FEATURE, VLM_FEATURE

ALPHAS = tuple(10.0**k for k in range(-3, 5))  # times the mean kernel diagonal


@dataclass
class ProbeRow:
    feature: str
    readout: str  # "flattened" | "mean-pooled" | "joints"
    dims: int
    r2: float
    rmse: float  # in the target's units


@dataclass
class ProbeResult:
    cache: str
    target: str
    samples: int
    episodes: int
    target_std: float
    rows: list[ProbeRow]


def target_index(store, target: str) -> tuple[int, str]:
    """(index into environment_state, display name) of `target`: a name from the dataset's
    info.json (e.g. `box.x`) or an index."""
    if not store.env_state_dim:
        raise UserError(
            f"{store.path}: the cache has no '{ENV_STATE_FEATURE}' (record demos with object poses, "
            "then extract again) so there is no target to probe"
        )
    names = _env_state_names(store)
    if target.isdigit() and int(target) < store.env_state_dim:
        i = int(target)
        return i, names[i] if names else f"{ENV_STATE_FEATURE}[{i}]"
    if target in names:
        return names.index(target), target
    known = ", ".join(names) if names else f"indices 0..{store.env_state_dim - 1}"
    raise UserError(f"--target {target!r}: not a field of {ENV_STATE_FEATURE} in {store.path} ({known})")


def _env_state_names(store) -> list[str]:
    from pvi_pipeline.data.lerobot import open_dataset

    for ds in store.layout.datasets:
        if Path(ds.root).is_dir():
            return open_dataset(ds.root).env_state_names
    return []


def read_samples(store, names: list[str], units: np.ndarray, rows: np.ndarray):
    """({name: float32 [n, ...]}, order): the cached rows (units[i], rows[i]) of each feature, read
    one unit at a time (large features: sample by sample); row j of every array is sample
    order[j]."""
    import torch

    from pvi_pipeline.cache.loader import to_torch
    from pvi_pipeline.cache.quantize import dequantize, scale_name

    logical = {n: store.layout.features[n].logical_dtype for n in names if n in store.layout.features}
    out = {name: [] for name in names}
    order = []
    for unit in dict.fromkeys(units):
        mine = np.flatnonzero(units == unit)
        order.append(mine)
        for name in names:  # checked reads: a damaged chunk file is a UserError naming it
            spec = store.layout.features[name]
            if spec.large:
                array = store.open_array(name, unit)
                values = np.stack([store.read_sample(name, unit, int(r), array) for r in rows[mine]])
            else:
                values = store.read_unit(unit, [name])[name][rows[mine]]
            if spec.quantized:  # codes and their scales -> the values
                scales = np.stack([store.read_sample(scale_name(name), unit, int(r)) for r in rows[mine]])
                codes = torch.from_numpy(np.ascontiguousarray(values))
                values = dequantize(codes, torch.from_numpy(scales), spec.storage, torch.float32).numpy()
            elif name in logical:
                values = to_torch(np.ascontiguousarray(values), logical[name]).float().numpy()
            out[name].append(np.asarray(values, dtype=np.float32))
    return {name: np.concatenate(parts) for name, parts in out.items()}, np.concatenate(order)


def load_probe_data(store, features: list[str], max_samples: int, seed: int):
    """(X by feature [n, tokens, d] float32, target env_state [n, E], joints [n, S], episode ids [n]),
    at most `max_samples` samples drawn evenly at random (seeded) from the committed ones."""
    manifest = store.manifest()
    n = manifest.num_rows
    if n == 0:
        raise UserError(f"{store.path}: no committed samples; run `pvi-pipeline extract` first")
    pick = np.sort(np.random.default_rng(seed).permutation(n)[: min(n, max_samples)])
    units = np.asarray(manifest.column("unit").to_pylist())[pick]
    rows = manifest.column("sample").to_numpy()[pick]
    episodes = (
        manifest.column("dataset_index").to_numpy()[pick] * 1_000_000
        + manifest.column("episode_index").to_numpy()[pick]
    )
    stacked, order = read_samples(store, [*features, ENV_STATE_FEATURE, "state"], units, rows)
    feats = {name: stacked[name] for name in features}
    episodes = episodes[order]
    return feats, stacked[ENV_STATE_FEATURE], stacked["state"], episodes


def _ridge_path(k_train: np.ndarray, y_train: np.ndarray, k_test: np.ndarray) -> dict[float, np.ndarray]:
    """Linear-kernel ridge predictions for every ALPHAS entry from one eigendecomposition of the
    train Gram matrix; the regularization is alpha times its mean diagonal, the intercept y's mean."""
    scale = float(np.mean(np.diag(k_train))) or 1.0
    mu = y_train.mean()
    eigval, eigvec = np.linalg.eigh(k_train)
    projected = eigvec.T @ (y_train - mu)
    return {a: k_test @ (eigvec @ (projected / (eigval + a * scale))) + mu for a in ALPHAS}


def _pick_alpha(k: np.ndarray, y: np.ndarray, inner: np.ndarray) -> float:
    """The ALPHAS entry with the least error on the `inner` rows when fitted on the rest."""
    fit = ~inner
    preds = _ridge_path(k[fit][:, fit], y[fit], k[inner][:, fit])
    return min(ALPHAS, key=lambda a: float(np.mean((preds[a] - y[inner]) ** 2)))


def _folds(groups: np.ndarray, k: int, seed: int) -> list[np.ndarray]:
    """Episode ids split into k groups (seeded)."""
    unique = np.random.default_rng(seed).permutation(np.unique(groups))
    return [part for part in np.array_split(unique, k) if len(part)]


def cross_validated_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, seed: int = 0):
    """(R^2, RMSE) of out-of-fold ridge predictions of y [n] from x [n, d], folds by episode."""
    err = cross_validated_predictions(x, y, groups, folds, seed) - y
    ss_tot = float(np.sum((y - y.mean()) ** 2)) or 1.0
    return 1.0 - float(np.sum(err**2)) / ss_tot, float(np.sqrt(np.mean(err**2)))


def cross_validated_predictions(
    x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, seed: int = 0
) -> np.ndarray:
    """Out-of-fold ridge predictions of y [n] from x [n, d] (folds by episode, alpha picked on an
    inner episode split of each training fold)."""
    x = x.reshape(len(x), -1).astype(np.float64)
    pred = np.empty_like(y, dtype=np.float64)
    for held in _folds(groups, folds, seed):
        test = np.isin(groups, held)
        train = ~test
        mu, sd = x[train].mean(0), x[train].std(0) + 1e-8
        xs = (x - mu) / sd
        k_train = xs[train] @ xs[train].T
        inner = np.isin(groups[train], _folds(groups[train], 4, seed + 1)[0])  # an inner episode split
        alpha = _pick_alpha(k_train, y[train], inner)
        pred[test] = _ridge_path(k_train, y[train], xs[test] @ xs[train].T)[alpha]
    return pred


def probe_cache(
    cache: str | Path,
    target: str,
    features: list[str] | None = None,
    max_samples: int = 1500,
    folds: int = 5,
    seed: int = 0,
) -> ProbeResult:
    from pvi_pipeline.cache import CacheStore

    store = CacheStore.open(cache)
    index, name = target_index(store, target)
    available = [f for f in [*store.encoders, VLM_FEATURE] if f in store.layout.features]
    features = features or available
    unknown = [f for f in features if f not in available]
    if unknown:
        from pvi_pipeline.encoders.names import did_you_mean

        raise UserError(
            f"--feature {unknown[0]!r}: not cached in {store.path} (it holds {', '.join(available)})"
            f"{did_you_mean(unknown[0], available)}"
        )
    feats, env, joints, episodes = load_probe_data(store, features, max_samples, seed)
    if len(np.unique(episodes)) < folds:
        raise UserError(
            f"{store.path}: {len(np.unique(episodes))} episodes in the cache, fewer than --folds {folds}; "
            "a probe needs held-out episodes"
        )
    y = env[:, index].astype(np.float64)
    rows = []
    for f in features:
        for readout, x in (("flattened", feats[f]), ("mean-pooled", feats[f].mean(axis=1))):
            r2, rmse = cross_validated_r2(x, y, episodes, folds, seed)
            rows.append(ProbeRow(f, readout, int(np.prod(x.shape[1:])), r2, rmse))
    r2, rmse = cross_validated_r2(joints, y, episodes, folds, seed)
    rows.append(ProbeRow("state", "joints", joints.shape[1], r2, rmse))
    return ProbeResult(str(store.path), name, len(y), len(np.unique(episodes)), float(y.std()), rows)


def format_probe(result: ProbeResult) -> str:
    lines = [
        f"probe {result.cache}: target {result.target} (std {result.target_std:.4g}) from {result.samples} "
        f"samples of {result.episodes} episodes; ridge, cross-validated by episode",
        "",
        "| feature | readout | dims | R^2 (held-out episodes) | RMSE |",
        "|---|---|---|---|---|",
    ]
    for r in result.rows:
        lines.append(f"| {r.feature} | {r.readout} | {r.dims} | {r.r2:.3f} | {r.rmse:.4g} |")
    return "\n".join(lines)
