"""Write LeRobot v3.0 datasets one episode at a time, resumable after an interruption.

Layout choice: v3.0 allows many files per chunk and locates every episode only through
`meta/episodes/*.parquet` (chunk/file indices, row range, per-camera video time range). This
writer gives each episode its own data file and its own mp4 per camera (`file-<ep % 1000>` in
`chunk-<ep // 1000>`), with `from_timestamp = 0`. That keeps each episode an atomic unit:

1. the mp4s and the parquet are written under temporary names and renamed into place;
2. a commit record `meta/pvi_commits/episode_<ep>.json` is written last (temp + rename);
3. `finalize()` rebuilds `meta/info.json`, `meta/tasks.parquet`, `meta/episodes/...parquet`,
   `meta/stats.json` and `meta/pvi_seeds.json` from the commit records only.

A run killed mid-episode leaves at most stray files without a commit record; the writer deletes
them when it opens and when it finalizes (LeRobot globs every file under data/ and videos/), and
reopening it (same root, same schema) continues at the next episode index, so no episode is ever
duplicated or half-visible. `finalize()` runs on context exit even after an exception, so an
interrupted dataset is still loadable with the episodes it has. A lock file
(`meta/pvi_writer.lock`, flock) keeps a second process from writing the same folder.

The real lerobot 0.4.4 `LeRobotDataset(repo_id, root=...)` loads this layout
(bench/bench_lerobot_compat.py): state/action bit-exact, frames equal to a PyAV decode.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pvi_pipeline.atomic import replacing, write_json_atomic
from pvi_pipeline.data import lerobot_format as fmt
from pvi_pipeline.data.lerobot_format import DatasetError
from pvi_pipeline.data.stats import compute_stats, image_stats, merge_image_stats
from pvi_pipeline.data.video import VideoSpec, write_video
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.keys import ACTION, OBS_ENV_STATE, OBS_STATE, image_key


@dataclass
class DatasetSchema:
    """What every episode of one dataset shares. Saved as `meta/pvi_writer.json`; resuming with a
    different schema is refused."""

    fps: int
    views: list[str]
    image_size: tuple[int, int]  # (H, W)
    state_dim: int = 14
    action_dim: int = 14
    state_names: list[str] | None = None
    action_names: list[str] | None = None
    robot_type: str = "aloha_mujoco"
    video: VideoSpec = field(default_factory=VideoSpec)
    # `observation.environment_state` (object poses, low-dim mode): one name per dimension;
    # empty = the dataset has no such feature.
    env_state_names: list[str] = field(default_factory=list)

    @property
    def env_state_dim(self) -> int:
        return len(self.env_state_names)

    def vector_features(self) -> dict[str, int]:
        """The float vector features of every frame, key -> width (environment_state if any)."""
        env = {OBS_ENV_STATE: self.env_state_dim} if self.env_state_dim else {}
        return {OBS_STATE: self.state_dim} | env | {ACTION: self.action_dim}

    def to_dict(self) -> dict:
        # env_state_names only when present: a schema saved before the feature existed still
        # equals its reloaded self, so those datasets resume.
        env = {"env_state_names": list(self.env_state_names)} if self.env_state_names else {}
        return {
            "fps": self.fps,
            "views": list(self.views),
            "image_size": list(self.image_size),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "state_names": self.state_names,
            "action_names": self.action_names,
            "robot_type": self.robot_type,
            "video": self.video.to_dict(),
        } | env

    @classmethod
    def from_dict(cls, d: dict) -> DatasetSchema:
        d = dict(d)
        d["image_size"] = tuple(d["image_size"])
        d["video"] = VideoSpec(**d["video"])
        d["env_state_names"] = list(d.get("env_state_names") or [])
        return cls(**d)


class LeRobotWriter:
    """Append episodes to a v3.0 dataset at `root`.

    >>> with LeRobotWriter(root, DatasetSchema(fps=50, views=["cam_high"], image_size=(240, 320))) as w:
    ...     w.add_episode({"cam_high": frames}, state, action, task="pick the cube", seed=7)

    Reopening an existing root continues it (`resume=True`, the default); `resume=False` refuses
    a root that already holds committed episodes.
    """

    def __init__(
        self, root: str | Path, schema: DatasetSchema | None = None, resume: bool = True, **schema_kwargs
    ):
        self.root = Path(root)
        # Either a DatasetSchema or its fields as keywords: LeRobotWriter(root, fps=50, views=[...], image_size=(H, W)).
        schema = schema or DatasetSchema(**schema_kwargs)
        self.schema = schema
        if int(schema.fps) != schema.fps or schema.fps <= 0:
            raise UserError(f"{self.root}: LeRobot needs a positive integer fps, got {schema.fps}")
        h, w = schema.image_size
        if h % 2 or w % 2:
            raise UserError(f"{self.root}: image size must be even for yuv420p video, got {h}x{w}")
        self._lock = self._acquire_lock()
        try:
            self._records = self._load_commits()
            self._check_can_continue(resume)
        except BaseException:
            self._lock.close()
            raise
        self._remove_uncommitted()
        write_json_atomic(self.root / fmt.WRITER_FILE, schema.to_dict())

    def _check_can_continue(self, resume: bool) -> None:
        schema_path = self.root / fmt.WRITER_FILE
        if not self._records and (self.root / "meta" / "info.json").exists():
            # A dataset from another writer (e.g. lerobot itself): its files have no commit records.
            raise UserError(f"{self.root}: is a dataset not written by LeRobotWriter; refusing to modify it")
        if self._records and not resume:
            raise UserError(
                f"{self.root}: holds {len(self._records)} committed episodes; pass resume=True to continue it "
                "or choose an empty folder"
            )
        if self._records and schema_path.exists():
            saved = json.loads(schema_path.read_text())
            if saved != self.schema.to_dict():
                raise UserError(
                    f"{schema_path}: dataset was written with a different schema; refusing to mix. "
                    f"saved={saved} requested={self.schema.to_dict()}"
                )

    # ---------------------------------------------------------------- committed state
    def _acquire_lock(self):
        """One writer per dataset folder: a second process would race for the same episode index."""
        import fcntl

        path = self._lock_path
        path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            handle = open(path, "w")  # held open for the writer's lifetime
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError as err:
                handle.close()
                raise UserError(
                    f"{self.root}: another LeRobotWriter (process) is writing this dataset"
                ) from err
            try:  # the holder before us removes the file on close: make sure ours is the live one
                if os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino:
                    return handle
            except FileNotFoundError:
                pass
            handle.close()

    @property
    def _lock_path(self) -> Path:
        return self.root / fmt.WRITER_FILE.replace(".json", ".lock")

    def _remove_uncommitted(self) -> None:
        """Delete files of episodes without a commit record (left by a killed run) and temp files,
        so that LeRobot, which globs data/*/*.parquet, never sees rows missing from the metadata."""
        n = len(self._records)
        for pattern in ("data/*/*", "videos/*/*/*"):
            for path in self.root.glob(pattern):
                if path.name.startswith(".") and path.name.endswith(".tmp"):
                    path.unlink()
                    continue
                chunk, name = path.parent.name, path.stem
                if chunk.startswith("chunk-") and name.startswith("file-"):
                    position = int(chunk[6:]) * fmt.CHUNKS_SIZE + int(name[5:])
                    if position >= n:
                        path.unlink()

    def _load_commits(self) -> list[dict]:
        commits = sorted((self.root / fmt.COMMITS_DIR).glob("episode_*.json"))
        records = [json.loads(p.read_text()) for p in commits]
        for i, rec in enumerate(records):
            if rec["episode_index"] != i:
                raise DatasetError(
                    commits[i],
                    i,
                    "episode_index",
                    f"commit records are not contiguous (found {rec['episode_index']})",
                )
        return records

    @property
    def num_episodes(self) -> int:
        """Committed episodes so far."""
        return len(self._records)

    @property
    def records(self) -> list[dict]:
        """Commit records (episode_index, task, length, seed, extra, ...), in episode order."""
        return list(self._records)

    def _tasks(self) -> list[str]:
        tasks: list[str] = []
        for rec in self._records:
            if rec["task"] not in tasks:
                tasks.append(rec["task"])
        return tasks

    # ---------------------------------------------------------------- one episode
    def _check_episode(
        self,
        frames: dict[str, np.ndarray],
        state: np.ndarray,
        action: np.ndarray,
        env_state: np.ndarray | None = None,
    ) -> int:
        ep = self.num_episodes
        n = len(state)
        s = self.schema
        where = self.root
        if set(frames) != set(s.views):
            raise DatasetError(
                where, ep, "frames", f"views {sorted(frames)} != schema views {sorted(s.views)}"
            )
        if state.shape != (n, s.state_dim) or n == 0:
            raise DatasetError(where, ep, OBS_STATE, f"expected [T, {s.state_dim}], got {state.shape}")
        if action.shape != (n, s.action_dim):
            raise DatasetError(
                where,
                ep,
                ACTION,
                f"expected [{n}, {s.action_dim}] (as many rows as state), got {action.shape}",
            )
        e = s.env_state_dim
        if env_state is not None and not e:
            raise DatasetError(where, ep, OBS_ENV_STATE, "given, but the schema has no env_state_names")
        if e and (env_state is None or env_state.shape != (n, e)):
            got = None if env_state is None else env_state.shape
            raise DatasetError(where, ep, OBS_ENV_STATE, f"expected [{n}, {e}] (env_state_names), got {got}")
        vectors = ((OBS_STATE, state), (ACTION, action), (OBS_ENV_STATE, env_state))
        for name, arr in vectors:
            if arr is not None and not np.isfinite(arr).all():
                raise DatasetError(where, ep, name, "contains NaN or inf")
        for view, fr in frames.items():
            want = (n, *s.image_size, 3)
            if fr.shape != want or fr.dtype != np.uint8:
                raise DatasetError(
                    where, ep, image_key(view), f"expected uint8 {want}, got {fr.dtype} {fr.shape}"
                )
        return n

    def add_episode(
        self,
        frames: dict[str, np.ndarray],
        state: np.ndarray,
        action: np.ndarray,
        task: str,
        seed: int | None = None,
        extra: dict | None = None,
        env_state: np.ndarray | None = None,
    ) -> int:
        """Write and commit one episode; returns its episode index.

        frames: view -> uint8 [T, H, W, 3]; state float32 [T, S]; action float32 [T, A];
        env_state float32 [T, E] (`observation.environment_state`), given iff the schema has
        env_state_names. seed and extra (JSON-able) are kept in the commit record and in
        `meta/pvi_seeds.json`.
        """
        state = np.asarray(state, dtype=np.float32)
        action = np.asarray(action, dtype=np.float32)
        if env_state is not None:
            env_state = np.asarray(env_state, dtype=np.float32)
            if env_state.ndim == 2 and env_state.shape[1] == 0:  # [T, 0]: a task without objects
                env_state = None
        n = self._check_episode(frames, state, action, env_state)
        vectors = {OBS_STATE: state, OBS_ENV_STATE: env_state, ACTION: action}
        vectors = {k: vectors[k] for k in self.schema.vector_features()}
        ep = self.num_episodes
        chunk, file = fmt.chunk_file(ep)
        start = self._records[-1]["dataset_to_index"] if self._records else 0
        tasks = self._tasks()
        task_index = tasks.index(task) if task in tasks else len(tasks)
        fps = self.schema.fps

        videos = {}
        for view in self.schema.views:
            key = image_key(view)
            final = self.root / fmt.VIDEO_PATH_V30.format(video_key=key, chunk_index=chunk, file_index=file)
            with replacing(final) as tmp:
                write_video(tmp, frames[view], fps, self.schema.video)
            videos[key] = {
                "chunk_index": chunk,
                "file_index": file,
                "from_timestamp": 0.0,
                "to_timestamp": n / fps,  # exact frame_count / fps, never a sum of probed durations
                "stats": image_stats(frames[view]),
            }

        frame_index = np.arange(n, dtype=np.int64)
        table = pa.table(
            {
                **{k: fmt.vector_array(v, v.shape[1]) for k, v in vectors.items()},
                "timestamp": pa.array((frame_index / fps).astype(np.float32)),
                "frame_index": pa.array(frame_index),
                "episode_index": pa.array(np.full(n, ep, dtype=np.int64)),
                "index": pa.array(start + frame_index),
                "task_index": pa.array(np.full(n, task_index, dtype=np.int64)),
            }
        )
        data_path = self.root / fmt.DATA_PATH_V30.format(chunk_index=chunk, file_index=file)
        fmt.write_parquet_atomic(data_path, table)

        record = {
            "episode_index": ep,
            "task": task,
            "task_index": task_index,
            "length": n,
            "seed": seed,
            "extra": extra or {},
            "data": {"chunk_index": chunk, "file_index": file},
            "dataset_from_index": start,
            "dataset_to_index": start + n,
            "videos": videos,
            "stats": {k: compute_stats(v) for k, v in vectors.items()},
        }
        # The commit record goes last: an episode exists only once it is here.
        write_json_atomic(self.root / fmt.COMMITS_DIR / f"episode_{ep:06d}.json", record)
        self._records.append(record)
        return ep

    # ---------------------------------------------------------------- metadata
    def _features(self) -> dict:
        s = self.schema
        h, w = s.image_size
        feats: dict[str, dict] = {
            OBS_STATE: {"dtype": "float32", "shape": [s.state_dim], "names": s.state_names},
            ACTION: {"dtype": "float32", "shape": [s.action_dim], "names": s.action_names},
        }
        if s.env_state_dim:
            feats[OBS_ENV_STATE] = {
                "dtype": "float32",
                "shape": [s.env_state_dim],
                "names": list(s.env_state_names),
            }
        for view in s.views:
            feats[image_key(view)] = {
                "dtype": "video",
                "shape": [h, w, 3],
                "names": ["height", "width", "channels"],
                "info": {
                    "video.height": h,
                    "video.width": w,
                    "video.codec": s.video.codec_name(),
                    "video.pix_fmt": s.video.pix_fmt,
                    "video.is_depth_map": False,
                    "video.fps": s.fps,
                    "video.channels": 3,
                    "has_audio": False,
                    "is_depth_map": False,
                    "video.g": s.video.gop,
                    "video.crf": s.video.crf,
                    "video.preset": s.video.preset,
                    "video.video_backend": "pyav",
                },
            }
        for name, feat in fmt.DEFAULT_FEATURES.items():
            feats[name] = dict(feat)
        # The v2.1 -> v3 converter adds fps to every non-video feature; do the same.
        for feat in feats.values():
            if feat["dtype"] != "video":
                feat["fps"] = s.fps
        return feats

    def _episodes_table(self, tasks: list[str]) -> pa.Table:
        recs = self._records
        cols: dict[str, list] = {
            "episode_index": [r["episode_index"] for r in recs],
            "tasks": [[r["task"]] for r in recs],
            "length": [r["length"] for r in recs],
            "data/chunk_index": [r["data"]["chunk_index"] for r in recs],
            "data/file_index": [r["data"]["file_index"] for r in recs],
            "dataset_from_index": [r["dataset_from_index"] for r in recs],
            "dataset_to_index": [r["dataset_to_index"] for r in recs],
        }
        for view in self.schema.views:
            key = image_key(view)
            for col in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
                cols[f"videos/{key}/{col}"] = [r["videos"][key][col] for r in recs]
        cols["meta/episodes/chunk_index"] = [0] * len(recs)
        cols["meta/episodes/file_index"] = [0] * len(recs)
        for feat in self.schema.vector_features():
            for stat in ("min", "max", "mean", "std", "count", "q01", "q99"):
                cols[f"stats/{feat}/{stat}"] = [r["stats"][feat][stat] for r in recs]
        cols["pvi/seed"] = [r["seed"] for r in recs]
        types = {c: pa.int64() for c in cols if c.endswith("_index") or c in ("length", "pvi/seed")}
        types.update({c: pa.float64() for c in cols if c.endswith("_timestamp")})
        types["tasks"] = pa.list_(pa.string())
        types.update(
            {c: pa.list_(pa.float64()) for c in cols if c.startswith("stats/") and not c.endswith("count")}
        )
        types.update({c: pa.list_(pa.int64()) for c in cols if c.endswith("/count")})
        return pa.table({c: pa.array(v, types.get(c)) for c, v in cols.items()})

    def _aggregate_stats(self) -> dict:
        """Exact state/action (and environment_state) stats over every committed frame; image
        stats merged per episode."""
        stats: dict[str, dict] = {}
        parts: dict[str, list[np.ndarray]] = {k: [] for k in self.schema.vector_features()}
        for rec in self._records:
            path = self.root / fmt.DATA_PATH_V30.format(**rec["data"])
            table = pq.read_table(path, columns=list(parts))
            for name in parts:
                col = table.column(name).combine_chunks()
                parts[name].append(col.values.to_numpy().reshape(len(col), -1))
        for name, arrs in parts.items():
            stats[name] = compute_stats(np.concatenate(arrs))
        for view in self.schema.views:
            key = image_key(view)
            stats[key] = merge_image_stats([r["videos"][key]["stats"] for r in self._records])
        return stats

    def finalize(self) -> Path:
        """Rebuild every metadata file from the commit records; `meta/info.json` is written last."""
        self._remove_uncommitted()
        if not self._records:
            return self.root
        tasks = self._tasks()
        meta = self.root / "meta"
        fmt.write_parquet_atomic(meta / "tasks.parquet", fmt.tasks_table(tasks))
        fmt.write_parquet_atomic(
            self.root / fmt.EPISODES_PATH_V30.format(chunk_index=0, file_index=0), self._episodes_table(tasks)
        )
        write_json_atomic(meta / "stats.json", self._aggregate_stats())
        seeds = {
            "episodes": [
                {"episode_index": r["episode_index"], "task": r["task"], "seed": r["seed"], **r["extra"]}
                for r in self._records
            ]
        }
        write_json_atomic(self.root / fmt.SEEDS_FILE, seeds)
        total = self._records[-1]["dataset_to_index"]
        info = {
            "codebase_version": fmt.V30,
            "robot_type": self.schema.robot_type,
            "total_episodes": len(self._records),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": fmt.CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": int(self.schema.fps),
            "splits": {"train": f"0:{len(self._records)}"},
            "data_path": fmt.DATA_PATH_V30,
            "video_path": fmt.VIDEO_PATH_V30 if self.schema.views else None,
            "features": self._features(),
        }
        write_json_atomic(meta / "info.json", info)
        return self.root

    def __enter__(self) -> LeRobotWriter:
        return self

    def close(self) -> None:
        """Finalize and release the folder lock."""
        try:
            self.finalize()
        finally:  # removed while still held, so no later writer can lock a file that is gone
            self._lock_path.unlink(missing_ok=True)
            self._lock.close()

    def __exit__(self, *exc) -> None:
        # Also on error/KeyboardInterrupt: the committed episodes stay a valid dataset.
        self.close()
