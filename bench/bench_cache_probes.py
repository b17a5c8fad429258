"""What each cache setting keeps: two cross-validated ridge probes of the V-JEPA2 tokens of cued_pick.

    pvi-pipeline demos --task cued_pick --episodes 120 --seed 0 --image-size 96x128 --out D
    pvi-pipeline extract --dataset D --out C.zarr --encoder vjepa2-tiny --vlm none --frames 8 \
        --anchor-stride 2
    python bench/bench_cache_probes.py --dataset D --cache C.zarr

The cache holds the encoder's exact values (plain storage). Each setting is applied to them as
`extract` would have stored them, which is exact for each storage type (extract quantizes the
encoder's values with the same `cache.quantize` functions: `roundtrip`) and for the token
selections (`--last-tubelet-only` keeps the newest time slot's tokens; `--pool 2` averages 2 x 2
patches of each slot, as the encoders do; `mean` keeps one token, the mean of all).

- cue: the side the expert picks (+-1, read from its actions as bench/probe_cue_side.py does),
  from the anchors of the dark interval (steps [60, 80): the lamp is off, the arms at home), so
  only a memory of the first second tells it.
- cube x: `cube_left.x` (environment_state) from the anchors before step 50.

Probes are `cache.probe.cross_validated_r2` (ridge, 5 folds split by episode, seeded): R^2 and
RMSE. Prints one markdown row per setting.
"""

from __future__ import annotations

import argparse

import numpy as np

SETTINGS = ["plain", "int8", "int8-g32", "fp8-e4m3", "int4-g32", "last-tubelet", "last-tubelet+int8",
            "last-tubelet+int4-g32", "pool2", "mean"]  # fmt: skip
CUE_STEPS = (60, 80)
POSITION_BEFORE = 50


def transform(x: np.ndarray, setting: str, grid: list[int]) -> np.ndarray:
    """Tokens [n, N, d] (float32) as a cache with `setting` would give them back."""
    import torch

    from pvi_pipeline.cache.quantize import roundtrip

    views, slots, rows, cols = grid
    n, _, d = x.shape
    tokens = x.reshape(n, views, slots, rows, cols, d)
    parts = setting.split("+")
    if parts[0] == "last-tubelet":
        tokens = tokens[:, :, -1:]
        parts = parts[1:] or ["plain"]
    elif parts[0] == "pool2":
        t = torch.from_numpy(np.ascontiguousarray(tokens)).reshape(n * views * slots, rows, cols, d)
        t = torch.nn.functional.avg_pool2d(t.permute(0, 3, 1, 2), 2).permute(0, 2, 3, 1)
        tokens = t.reshape(n, views, slots, rows // 2, cols // 2, d).numpy()
        parts = ["plain"]
    elif parts[0] == "mean":
        tokens = tokens.reshape(n, -1, d).mean(axis=1, keepdims=True)
        parts = ["plain"]
    flat = np.ascontiguousarray(tokens).reshape(n, -1, d)
    if parts[0] != "plain":
        flat = roundtrip(torch.from_numpy(flat), parts[0]).numpy()
    return flat.reshape(n, -1)


def cue_side(dataset: str, episode: int) -> float:
    """+1 when the expert picks with the left arm (its joints move more by step 200), else -1."""
    from pvi_pipeline.data.lerobot import load_episode

    a = load_episode(dataset, episode).action
    return 1.0 if np.abs(a[200, :6] - a[0, :6]).sum() > np.abs(a[200, 7:13] - a[0, 7:13]).sum() else -1.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--feature", default="vjepa2")
    ap.add_argument("--settings", nargs="+", default=SETTINGS)
    args = ap.parse_args()

    from pvi_pipeline.cache.probe import cross_validated_r2, read_samples, target_index
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.training.factory import aux_token_grid

    store = CacheStore.open(args.cache)
    if store.layout.features[args.feature].quantized:
        raise SystemExit(f"{args.cache}: {args.feature} is quantized; the probes need a plain cache")
    (num_tokens, _), _ = store.features[args.feature]
    grid = aux_token_grid(store.encoders[args.feature], store.window["num_frames"], num_tokens)
    m = store.manifest()
    frame, episode = m.column("frame_index").to_numpy(), m.column("episode_index").to_numpy()
    units, rows = np.asarray(m.column("unit").to_pylist()), m.column("sample").to_numpy()
    x_index, _ = target_index(store, "cube_left.x")
    probes = {}
    cue = np.flatnonzero((frame >= CUE_STEPS[0]) & (frame < CUE_STEPS[1]))
    side = {int(e): cue_side(args.dataset, int(e)) for e in np.unique(episode[cue])}
    values, order = read_samples(store, [args.feature], units[cue], rows[cue])
    probes["cue"] = (
        values[args.feature],
        np.array([side[int(e)] for e in episode[cue][order]]),
        episode[cue][order],
    )
    early = np.flatnonzero(frame < POSITION_BEFORE)
    values, order = read_samples(store, [args.feature, "environment_state"], units[early], rows[early])
    probes["cube x"] = (
        values[args.feature],
        values["environment_state"][:, x_index] * 100,
        episode[early][order],
    )

    print(f"{args.cache}: {args.feature} tokens {grid} (views, time slots, rows, cols); "
          f"cue n = {len(cue)} anchors in steps {list(CUE_STEPS)}, cube x n = {len(early)} before step "
          f"{POSITION_BEFORE}; {len(np.unique(episode))} episodes")  # fmt: skip
    print("| setting | tokens | cue R² (RMSE, side ±1) | cube x R² (RMSE, cm) |")
    print("|---|---|---|---|")
    for setting in args.settings:
        cells = []
        for x, y, groups in probes.values():
            feats = transform(x.reshape(len(x), num_tokens, -1), setting, grid)
            r2, rmse = cross_validated_r2(feats, y, groups)
            cells.append(f"{r2:.3f} ({rmse:.2f})")
        width = probes["cue"][0].size // (len(probes["cue"][0]) * num_tokens)
        tokens = transform(probes["cue"][0][:1].reshape(1, num_tokens, -1), setting, grid).size // width
        print(f"| {setting} | {tokens} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
