"""Load a dataset written by `pvi-pipeline demos` with the real `lerobot` package.

    pvi-pipeline demos --task transfer_cube --episodes 2 --out /tmp/demos --image-size 64x96
    .venv-lerobot/bin/python bench/bench_lerobot_compat.py /tmp/demos

Runs in any environment that has `lerobot` (it does not import pvi_pipeline, so a separate venv
with lerobot's own pins works); prints SKIP and exits 0 when lerobot is absent. Checks:
LeRobotDataset opens the folder with no Hub access; metadata (version, episodes, frames, fps,
tasks); the first frame of the first episode and the first and last frame of the last episode
(the v3.0 drift case of docs/reference/lerobot_format.md §4.1) for every camera; state/action equal the parquet
rows bit for bit; camera frames match a PyAV decode of the same mp4 (at the episode's
from_timestamp: the writer packs many episodes per file by default); `meta/stats.json` loads
with every LeRobot stat (min/max/mean/std/count/q01..q99) for every feature; a
`delta_timestamps` query of history frames 0.25 s apart (the window the feature cache uses)
resolves. Write with `--episodes` > 1 (and e.g. a small `video_files_size_in_mb` through the
writer) to exercise episodes that do not start a file.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("root", type=Path, help="dataset folder written by pvi-pipeline demos")
    args = parser.parse_args()
    try:
        import lerobot
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError as err:
        print(
            f"SKIP: lerobot is not importable here ({err}); install it in a separate venv, see this docstring"
        )
        return 0
    import av
    import numpy as np
    import pyarrow.parquet as pq
    import torch

    torch.set_num_threads(1)
    print(f"lerobot {lerobot.__version__} (torch {torch.__version__}, av {av.__version__})")
    ds = LeRobotDataset("local/pvi_demos", root=args.root)
    meta = ds.meta
    print(
        f"opened: codebase_version={meta.info['codebase_version']} episodes={ds.num_episodes} "
        f"frames={ds.num_frames} fps={ds.fps} video_backend={ds.video_backend}"
    )
    print(f"camera keys: {meta.camera_keys}")
    print(f"tasks: {list(meta.tasks.index)}")

    last_ep = ds.num_episodes - 1
    ep_meta = meta.episodes[last_ep]
    start, stop = int(ep_meta["dataset_from_index"]), int(ep_meta["dataset_to_index"])
    failures = 0
    for idx in (0, start, stop - 1):
        item = ds[idx]
        ep = int(item["episode_index"])
        fi = int(item["frame_index"])
        file_rows = pq.read_table(args.root / meta.get_data_file_path(ep))
        row = file_rows.filter(np.asarray(file_rows.column("index")) == idx)  # global index: packed files
        state = np.asarray(row.column("observation.state")[0].as_py(), np.float32)
        action = np.asarray(row.column("action")[0].as_py(), np.float32)
        exact = np.array_equal(item["observation.state"].numpy(), state) and np.array_equal(
            item["action"].numpy(), action
        )
        line = f"index {idx} (episode {ep}, frame {fi}, t={float(item['timestamp']):.3f}s, task={item['task']!r}): state/action exact={exact}"
        failures += not exact
        for key in meta.camera_keys:
            img = item[key]  # float [3, H, W] in [0, 1]
            path = args.root / meta.get_video_file_path(ep, key)
            with av.open(str(path)) as container:
                frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
            from_ts = float(meta.episodes[ep][f"videos/{key}/from_timestamp"])
            ref = frames[fi + round(from_ts * ds.fps)].astype(np.float32) / 255.0
            diff = float(np.abs(img.permute(1, 2, 0).numpy() - ref).mean())
            line += f"\n    {key}: shape {tuple(img.shape)} mean|lerobot - pyav| = {diff:.5f}"
            failures += diff > 0.01
        print(line)

    want = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    missing = {k: sorted(want - set(v)) for k, v in meta.stats.items() if want - set(v)}
    print(f"stats.json: {len(meta.stats)} features, missing stats: {missing or 'none'}")
    failures += bool(missing)

    # LeRobot requires delta_timestamps on the 1/fps grid; 0.25 s at 50 fps is 12.5 frames, so use
    # the frames data.windows picks for 4 fps (ties to the later frame): -0.74, -0.5, -0.24, 0.
    key = meta.camera_keys[0]
    deltas = [-math.ceil(k * ds.fps / 4 - 0.5) / ds.fps for k in (3, 2, 1, 0)]  # frames back, ties later
    hist = LeRobotDataset("local/pvi_demos", root=args.root, delta_timestamps={key: deltas})
    item = hist[stop - 1]
    print(
        f"delta_timestamps {deltas} on {key}: shape {tuple(item[key].shape)}, pad {item[f'{key}_is_pad'].tolist()}"
    )
    item = hist[start]
    print(
        f"  at the episode's first frame: pad {item[f'{key}_is_pad'].tolist()} (history before the start is padding)"
    )
    print("RESULT:", "OK" if failures == 0 else f"{failures} mismatches")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
