"""Is cued_pick's cue in the cached features? Cross-validated ridge (the `probe` command's,
episode-split) from each cached feature to the side the expert picks, per range of anchor steps.

    python bench/probe_cue_side.py --dataset DATASET --cache CACHE.zarr

The side of an episode is read from its actions: the arm whose joint targets moved more by
step 200. Prints R^2 and RMSE (target +-1) per feature and step range.
"""

from __future__ import annotations

import argparse

import numpy as np

from pvi_pipeline.cache.probe import cross_validated_r2, read_samples
from pvi_pipeline.cache.store import CacheStore
from pvi_pipeline.data.lerobot import load_episode

RANGES = ((60, 80), (100, 112), (130, 150))  # lamp dark and arms home / the arm starts / reaching


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--cache", required=True)
    ap.add_argument("--features", default="vjepa2,dinov2,vl_embs,state")
    args = ap.parse_args()
    store = CacheStore.open(args.cache)
    m = store.manifest()
    frame, episode = m.column("frame_index").to_numpy(), m.column("episode_index").to_numpy()
    units, rows = np.asarray(m.column("unit").to_pylist()), m.column("sample").to_numpy()
    side = {}
    for e in np.unique(episode):
        a = load_episode(args.dataset, int(e)).action
        side[e] = (
            1.0 if np.abs(a[200, :6] - a[0, :6]).sum() > np.abs(a[200, 7:13] - a[0, 7:13]).sum() else -1.0
        )
    for lo, hi in RANGES:
        pick = np.flatnonzero((frame >= lo) & (frame < hi))
        y = np.array([side[e] for e in episode[pick]])
        names = args.features.split(",")
        values, order = read_samples(store, names, units[pick], rows[pick])
        for name in names:
            r2, rmse = cross_validated_r2(values[name], y[order], episode[pick][order])
            print(f"steps [{lo}, {hi}) n={len(pick)} {name:8s} R2 {r2:.3f} rmse {rmse:.3f}", flush=True)


if __name__ == "__main__":
    main()
