"""Write LeRobot v3.0 datasets one episode at a time, resumable after an interruption.

Layout (the one LeRobot v3.0 writes, docs/reference/lerobot_format.md §2.2): episodes are packed
in order into `data/chunk-XXX/file-YYY.parquet` (one row group per episode, a global `index`
column) and, per camera, into `videos/<key>/chunk-XXX/file-YYY.mp4` (stream copy, no re-encode;
episode e of a file starts at `from_timestamp = frames before it / fps`). A stream moves to its
next file when the current one would reach `data_files_size_in_mb` / `video_files_size_in_mb`
(LeRobot's rules; `chunks_size` files per chunk folder); data and each camera roll over
independently. Every episode is located only through `meta/episodes/*.parquet`. `packed=False`
keeps the older one-file-per-episode layout (`file-<ep % 1000>`, `from_timestamp = 0`).

Atomicity: files are only ever replaced whole. Appending an episode writes the new version of
each touched file (old episodes + the new one) under a temporary name and renames it into
place; the commit record `meta/pvi_commits/episode_<ep>.json` is written last (temp + rename)
and says, per stream, which file holds the episode, where, and the file's size and frame count
once it is in. A crash in between leaves files holding an uncommitted episode: on open (and
after a failed `add_episode`, and in `finalize`) every file is checked against the last commit
record that names it; a file no record names is deleted, one of another size is cut back to its
committed episodes (row groups / packets copied again, so it is byte-for-byte what it was), and
temp files are swept. An episode is therefore never half-visible or duplicated, and a resumed
run continues at the next episode index with the result of an uninterrupted run. `finalize()`
(also on context exit after an exception) rebuilds `meta/info.json`, `meta/tasks.parquet`,
`meta/episodes/...parquet`, `meta/stats.json` and `meta/pvi_seeds.json` from the commit records
only, then, last, the checksum manifest `meta/pvi_checksums.json`: a kill anywhere in between
leaves a manifest that no longer matches, so the reader refuses the metadata and the next
writer (e.g. the re-run `demos`) rebuilds it (`metadata_is_current`). A lock file
(`meta/pvi_writer.lock`, flock) keeps a second process from writing the same folder; it is
removed on close.

Integrity: every parquet page carries a CRC (`write_page_checksum`), and each commit record
holds the sha256 of the files as written, which the manifest collects for the reader.

Stats are LeRobot's (`pvi_pipeline.data.stats`): per episode for every feature (vectors,
cameras per channel [3, 1, 1], and the index columns timestamp, frame_index, episode_index,
index, task_index), aggregated into `meta/stats.json` by LeRobot's `aggregate_stats` rules.

The real lerobot 0.4.4 `LeRobotDataset(repo_id, root=...)` loaded the one-file-per-episode
layout (bench/bench_lerobot_compat.py: state/action bit-exact, frames equal to a PyAV decode);
the packed layout is the one lerobot itself writes, but that bench has not been rerun on it.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pvi_pipeline.atomic import replacing, temp_path, write_json_atomic
from pvi_pipeline.data import lerobot_format as fmt
from pvi_pipeline.data.checksums import MANIFEST_FILE, file_sha256, read_manifest
from pvi_pipeline.data.lerobot_format import DatasetError
from pvi_pipeline.data.stats import aggregate_stats, column_stats, compute_stats, image_stats
from pvi_pipeline.data.video import VideoError, VideoSpec, concat_videos, write_video
from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.keys import ACTION, OBS_ENV_STATE, OBS_STATE, image_key

# Storage-layout fields of DatasetSchema (saved only when not the default, so datasets from
# before they existed keep resuming).
_LAYOUT_FIELDS = ("packed", "data_files_size_in_mb", "video_files_size_in_mb", "chunks_size")


@dataclass
class DatasetSchema:
    """What every episode of one dataset shares. Saved as `meta/pvi_writer.json`; resuming with a
    different schema is refused.

    The last four fields are the storage layout: `packed` (many episodes per file, LeRobot v3.0's
    own layout; False = one data file and one mp4 per camera per episode), the size bounds at
    which a data / video file is closed and the next one started (MB of 1024**2 bytes; LeRobot's
    defaults), and `chunks_size`, files per `chunk-XXX` folder."""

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
    packed: bool = True
    data_files_size_in_mb: float = fmt.DATA_FILES_SIZE_IN_MB
    video_files_size_in_mb: float = fmt.VIDEO_FILES_SIZE_IN_MB
    chunks_size: int = fmt.CHUNKS_SIZE

    @property
    def env_state_dim(self) -> int:
        return len(self.env_state_names)

    def vector_features(self) -> dict[str, int]:
        """The float vector features of every frame, key -> width (environment_state if any)."""
        env = {OBS_ENV_STATE: self.env_state_dim} if self.env_state_dim else {}
        return {OBS_STATE: self.state_dim} | env | {ACTION: self.action_dim}

    def to_dict(self) -> dict:
        # env_state_names only when present and layout fields only when not the default: a
        # schema saved before they existed still equals its reloaded self, so those datasets resume.
        env = {"env_state_names": list(self.env_state_names)} if self.env_state_names else {}
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        layout = {k: getattr(self, k) for k in _LAYOUT_FIELDS if getattr(self, k) != defaults[k]}
        d = {
            "fps": self.fps,
            "views": list(self.views),
            "image_size": list(self.image_size),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "state_names": self.state_names,
            "action_names": self.action_names,
            "robot_type": self.robot_type,
            "video": self.video.to_dict(),
        }
        return d | env | layout

    @classmethod
    def from_dict(cls, d: dict) -> DatasetSchema:
        d = dict(d)
        d["image_size"] = tuple(d["image_size"])
        d["video"] = VideoSpec(**d["video"])
        d["env_state_names"] = list(d.get("env_state_names") or [])
        return cls(**d)


def _mb(n_bytes: float) -> float:
    return n_bytes / fmt.BYTES_PER_MB


def _nested_float_type(value) -> pa.DataType:
    """list<double> nested as deep as `value` (a stat: [D], [1] or [3, 1, 1])."""
    t: pa.DataType = pa.float64()
    for _ in range(np.ndim(value)):
        t = pa.list_(t)
    return t


def metadata_is_current(root: str | Path) -> bool:
    """Whether the last `finalize` covered every committed episode and nothing it listed changed
    since: the manifest's episode count is the commit records', each metadata file hashes as it
    recorded, and the data and video files are the ones it lists, at its sizes (an episode
    committed but not finalized grows a file or adds one). Reads only; needs no writer lock."""
    root = Path(root)
    try:
        manifest = read_manifest(root)
    except DatasetError:
        return False
    records = committed_records(root)
    if manifest is None or not records or manifest.get("episodes") != len(records):
        return False
    listed = manifest["files"]
    if _stream_files(root) != {rel for rel in listed if not rel.startswith("meta/")}:
        return False
    for rel, want in listed.items():
        path = root / rel
        if not path.is_file() or path.stat().st_size != want.get("bytes"):
            return False
        if rel.startswith("meta/") and file_sha256(path) != want.get("sha256"):
            return False
    return True


def _stream_files(root: Path) -> set[str]:
    """The data and video files under root (`chunk-*/file-*`, as the writer names them)."""
    found = set()
    for base in ("data", "videos"):
        for path in (root / base).rglob("file-*") if (root / base).is_dir() else ():
            if path.is_file() and path.parent.name.startswith("chunk-"):
                found.add(path.relative_to(root).as_posix())
    return found


def lock_path(root: Path) -> Path:
    return Path(root) / fmt.WRITER_FILE.replace(".json", ".lock")


def remove_stale_lock(root: Path) -> bool:
    """Remove the writer lock file a killed writer left (nobody holds its flock); a live writer's
    is kept. True if one was removed. Lets a re-run that has nothing to write leave the folder as
    an uninterrupted run does."""
    import fcntl

    path = lock_path(root)
    try:
        handle = open(path, "r+")  # noqa: SIM115 (closed below)
    except FileNotFoundError:
        return False
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # a live writer holds it
        try:  # still the file we locked (a writer may have replaced it meanwhile)
            if os.stat(path).st_ino != os.fstat(handle.fileno()).st_ino:
                return False
        except FileNotFoundError:
            return False
        path.unlink()  # removed while held, as LeRobotWriter.close does
        return True


def committed_records(root: str | Path) -> list[dict]:
    """The commit records of `root`'s episodes, in episode order, read without the writer lock
    (a commit record is written atomically, after its episode's files)."""
    commits = sorted((Path(root) / fmt.COMMITS_DIR).glob("episode_*.json"))
    return [json.loads(p.read_text()) for p in commits]


class LeRobotWriter:
    """Append episodes to a v3.0 dataset at `root`.

    >>> with LeRobotWriter(root, DatasetSchema(fps=50, views=["cam_high"], image_size=(240, 320))) as w:
    ...     w.add_episode({"cam_high": frames}, state, action, task="pick the cube", seed=7)

    Schema fields may also be given as keywords, alone or to override `schema`'s:
    `LeRobotWriter(root, fps=50, views=[...], image_size=(H, W), video_files_size_in_mb=50)`.
    Reopening an existing root continues it (`resume=True`, the default); `resume=False` refuses
    a root that already holds committed episodes.
    """

    def __init__(
        self, root: str | Path, schema: DatasetSchema | None = None, resume: bool = True, **schema_kwargs
    ):
        self.root = Path(root)
        if schema is None:
            schema = DatasetSchema(**schema_kwargs)
        elif schema_kwargs:
            schema = dataclasses.replace(schema, **schema_kwargs)
        self.schema = schema
        if int(schema.fps) != schema.fps or schema.fps <= 0:
            raise UserError(f"{self.root}: LeRobot needs a positive integer fps, got {schema.fps}")
        h, w = schema.image_size
        if h % 2 or w % 2:
            raise UserError(f"{self.root}: image size must be even for yuv420p video, got {h}x{w}")
        if schema.chunks_size < 1 or schema.data_files_size_in_mb <= 0 or schema.video_files_size_in_mb <= 0:
            raise UserError(
                f"{self.root}: chunks_size and the file size bounds must be positive, got "
                f"{schema.chunks_size}, {schema.data_files_size_in_mb}, {schema.video_files_size_in_mb}"
            )
        self._lock = self._acquire_lock()
        try:
            self._records = self._load_commits()
            self._check_can_continue(resume)
            self._recover()
        except BaseException:
            self._lock_path.unlink(missing_ok=True)
            self._lock.close()
            raise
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
        return lock_path(self.root)

    def _load_commits(self) -> list[dict]:
        commits = sorted((self.root / fmt.COMMITS_DIR).glob("episode_*.json"))
        records = committed_records(self.root)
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

    # ---------------------------------------------------------------- files and streams
    def _data_path(self, entry: dict) -> Path:
        return self.root / fmt.DATA_PATH_V30.format(
            chunk_index=entry["chunk_index"], file_index=entry["file_index"]
        )

    def _video_path(self, key: str, entry: dict) -> Path:
        return self.root / fmt.VIDEO_PATH_V30.format(
            video_key=key, chunk_index=entry["chunk_index"], file_index=entry["file_index"]
        )

    @staticmethod
    def _entry(rec: dict, key: str | None) -> dict:
        """A commit record's entry for one stream: the data file (key None) or a camera's video."""
        return rec["data"] if key is None else rec["videos"][key]

    def _file_records(self, key: str | None, entry: dict) -> list[dict]:
        """The committed episodes whose stream `key` lies in the file `entry` names, in order."""
        where = (entry["chunk_index"], entry["file_index"])
        return [
            r
            for r in self._records
            if (self._entry(r, key)["chunk_index"], self._entry(r, key)["file_index"]) == where
        ]

    def _target(self, key: str | None, add_bytes: float) -> tuple[int, int, dict | None]:
        """(chunk, file, tail) for the next episode of a stream: tail is the last committed
        entry when the episode is appended to its file, None when it starts a new file.

        LeRobot's rollover rules: a data file is closed when its size plus its average bytes per
        row times the new rows would reach `data_files_size_in_mb`; a video file when its size
        plus the new episode's encoded size would reach `video_files_size_in_mb`. Files of
        records without a size (older writers) are never appended to."""
        s = self.schema
        tail = self._entry(self._records[-1], key) if self._records else None
        if tail is None:
            return 0, 0, None
        limit = s.data_files_size_in_mb if key is None else s.video_files_size_in_mb
        if s.packed and "file_bytes" in tail and _mb(tail["file_bytes"] + add_bytes) < limit:
            return tail["chunk_index"], tail["file_index"], tail
        return (*fmt.next_chunk_file(tail["chunk_index"], tail["file_index"], s.chunks_size), None)

    def _data_schema(self) -> pa.Schema:
        vectors = [pa.field(k, pa.list_(pa.float32(), d)) for k, d in self.schema.vector_features().items()]
        index = [pa.field("timestamp", pa.float32())]
        index += [pa.field(k, pa.int64()) for k in ("frame_index", "episode_index", "index", "task_index")]
        return pa.schema(vectors + index)

    def _committed_rows(self, path: Path, recs: list[dict]) -> list[pa.Table]:
        """The rows of the committed episodes `recs` that data file `path` holds (its first rows),
        one table per episode."""
        schema = self._data_schema()
        want = sum(r["length"] for r in recs)
        try:
            table = pq.read_table(path, columns=schema.names, page_checksum_verification=True).cast(schema)
        except (pa.ArrowException, OSError, KeyError) as err:
            raise DatasetError(
                path, recs[-1]["episode_index"], "data", f"cannot read parquet ({err})"
            ) from err
        if table.num_rows < want:
            raise DatasetError(
                path,
                recs[-1]["episode_index"],
                "data",
                f"{table.num_rows} rows, its committed episodes have {want}",
            )
        out, offset = [], 0
        for r in recs:
            part = table.slice(offset, r["length"])
            eps = part.column("episode_index").to_numpy()
            if not (eps == r["episode_index"]).all():
                raise DatasetError(
                    path, r["episode_index"], "episode_index", "rows are not the committed episode's"
                )
            out.append(part)
            offset += r["length"]
        return out

    def _write_data_file(self, path: Path, tables: list[pa.Table]) -> None:
        """Write a data parquet atomically, one row group per episode (so a reader's
        `episode_index` filter skips the other episodes by row-group statistics)."""
        schema = self._data_schema()
        with replacing(path) as tmp:
            with pq.ParquetWriter(tmp, schema, **fmt.PARQUET_WRITE_OPTIONS) as writer:
                for t in tables:
                    writer.write_table(t.cast(schema).combine_chunks(), row_group_size=max(1, t.num_rows))

    def _committed_files(self) -> dict[Path, tuple[str | None, dict]]:
        """Every data and video file of the committed episodes -> (stream key, the entry of the
        last commit record that names it: the file's committed state)."""
        files: dict[Path, tuple[str | None, dict]] = {}
        for rec in self._records:  # later records overwrite
            files[self._data_path(rec["data"])] = (None, rec["data"])
            for key, entry in rec["videos"].items():
                files[self._video_path(key, entry)] = (key, entry)
        return files

    def _recover(self) -> None:
        """Bring every file under data/ and videos/ back to what the commit records say.

        Temp files are deleted; a data or video file that no commit record names (an uncommitted
        episode's new file, or a stray file) is deleted; a file whose size differs from the one
        its last commit record saw holds an uncommitted episode and is cut back to the committed
        episodes (rewritten whole under a temp name and renamed). LeRobot globs
        data/*/*.parquet, so no row may exist that the metadata does not list."""
        expected = self._committed_files()
        for base in (self.root / "data", self.root / "videos"):
            if not base.is_dir():
                continue
            for path in sorted(base.rglob("*")):
                if not path.is_file():
                    continue
                if path.name.startswith(".") and ".tmp" in path.name:
                    path.unlink()
                elif path not in expected:
                    if path.parent.name.startswith("chunk-") and path.name.startswith("file-"):
                        path.unlink()
                else:
                    key, entry = expected[path]
                    size = entry.get("file_bytes")
                    if size is not None and path.stat().st_size != size:
                        self._truncate(path, key, entry)
            for folder in sorted(base.rglob("chunk-*"), reverse=True):
                if folder.is_dir() and not any(folder.iterdir()):
                    folder.rmdir()

    def _truncate(self, path: Path, key: str | None, entry: dict) -> None:
        recs = self._file_records(key, entry)
        if key is None:
            self._write_data_file(path, self._committed_rows(path, recs))
            return
        try:
            with replacing(path) as tmp:
                concat_videos(tmp, [(path, int(entry["to_frame"]))], self.schema.fps)
        except VideoError as err:
            raise DatasetError(path, recs[-1]["episode_index"], key, err.reason) from err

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
        `meta/pvi_seeds.json`. An episode that fails validation is refused before anything is
        written; one that fails while being written is rolled back (its files cut back to the
        committed episodes) before the error propagates.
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
        try:
            return self._write_episode(frames, vectors, n, task, seed, extra)
        except BaseException:
            self._recover()  # nothing of the failed episode stays visible
            raise

    def _write_episode(self, frames, vectors, n: int, task: str, seed, extra) -> int:
        s = self.schema
        ep = self.num_episodes
        start = self._records[-1]["dataset_to_index"] if self._records else 0
        tasks = self._tasks()
        task_index = tasks.index(task) if task in tasks else len(tasks)
        fps = s.fps

        videos = {}
        for view in s.views:
            key = image_key(view)
            scratch = temp_path(self.root / "videos" / key / f"episode_{ep:06d}.mp4")
            try:
                write_video(scratch, frames[view], fps, s.video)
                chunk, file, tail = self._target(key, scratch.stat().st_size)
                final = self._video_path(key, {"chunk_index": chunk, "file_index": file})
                first = int(tail["to_frame"]) if tail else 0
                if s.packed:  # stream copy of the committed frames of the file + the new ones
                    sources = ([(final, first)] if tail else []) + [(scratch, None)]
                    with replacing(final) as tmp:
                        concat_videos(tmp, sources, fps)
                else:  # one file per episode: the encoder's file itself
                    final.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(scratch, final)
            finally:
                scratch.unlink(missing_ok=True)
            videos[key] = {
                "chunk_index": chunk,
                "file_index": file,
                # exact frame_count / fps, never a sum of probed durations (#3177)
                "from_timestamp": first / fps,
                "to_timestamp": (first + n) / fps,
                "from_frame": first,
                "to_frame": first + n,
                "file_bytes": final.stat().st_size,
                "sha256": file_sha256(final),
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
        last = self._entry(self._records[-1], None) if self._records else None
        per_row = last["file_bytes"] / last["file_rows"] if last and "file_bytes" in last else 0.0
        chunk, file, tail = self._target(None, per_row * n)
        data_path = self._data_path({"chunk_index": chunk, "file_index": file})
        before = self._committed_rows(data_path, self._file_records(None, tail)) if tail else []
        self._write_data_file(data_path, [*before, table])
        first_row = int(tail["file_rows"]) if tail else 0

        record = {
            "episode_index": ep,
            "task": task,
            "task_index": task_index,
            "length": n,
            "seed": seed,
            "extra": extra or {},
            "data": {
                "chunk_index": chunk,
                "file_index": file,
                "from_row": first_row,
                "file_rows": first_row + n,
                "file_bytes": data_path.stat().st_size,
                "sha256": file_sha256(data_path),
            },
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

    def _episode_stats(self, rec: dict) -> dict[str, dict]:
        """One episode's stats for every feature: vectors and cameras (kept in its commit record)
        and the index columns (computed from the record: they are functions of it)."""
        n, ep = rec["length"], rec["episode_index"]
        frame_index = np.arange(n, dtype=np.int64)
        stats = dict(rec["stats"])
        for view in self.schema.views:
            key = image_key(view)
            stats[key] = rec["videos"][key]["stats"]
        stats["timestamp"] = column_stats((frame_index / self.schema.fps).astype(np.float32))
        stats["frame_index"] = column_stats(frame_index)
        stats["episode_index"] = column_stats(np.full(n, ep, dtype=np.int64))
        stats["index"] = column_stats(rec["dataset_from_index"] + frame_index)
        stats["task_index"] = column_stats(np.full(n, rec["task_index"], dtype=np.int64))
        return stats

    def _episodes_table(self, tasks: list[str], stats: list[dict[str, dict]]) -> pa.Table:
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
        types = {c: pa.int64() for c in cols if c.endswith("_index") or c == "length"}
        types.update({c: pa.float64() for c in cols if c.endswith("_timestamp")})
        types["tasks"] = pa.list_(pa.string())
        for feat in stats[0]:
            # stats present for every episode (records of older writers may lack some quantiles)
            for stat in [k for k in stats[0][feat] if all(k in s[feat] for s in stats)]:
                col = f"stats/{feat}/{stat}"
                cols[col] = [s[feat][stat] for s in stats]
                types[col] = pa.list_(pa.int64()) if stat == "count" else _nested_float_type(cols[col][0])
        cols["pvi/seed"] = [r["seed"] for r in recs]
        types["pvi/seed"] = pa.int64()
        return pa.table({c: pa.array(v, types[c]) for c, v in cols.items()})

    def finalize(self) -> Path:
        """Rebuild every metadata file from the commit records, then the checksum manifest.

        Each file is replaced atomically, but a kill between two of them leaves metadata of
        different commits: the manifest, written last, is what says the metadata is complete
        (`metadata_is_current`), and the reader refuses metadata files it does not list as they
        are. Re-opening the writer and closing it rebuilds them all."""
        self._recover()
        if not self._records:
            return self.root
        tasks = self._tasks()
        meta = self.root / "meta"
        stats = [self._episode_stats(r) for r in self._records]
        episodes_path = self.root / fmt.EPISODES_PATH_V30.format(chunk_index=0, file_index=0)
        fmt.write_parquet_atomic(meta / "tasks.parquet", fmt.tasks_table(tasks))
        fmt.write_parquet_atomic(episodes_path, self._episodes_table(tasks, stats))
        # LeRobot's aggregate_stats over the per-episode stats (min/max exact, mean/std pooled,
        # quantiles count-weighted averages of the episodes').
        write_json_atomic(meta / "stats.json", {k: aggregate_stats([s[k] for s in stats]) for k in stats[0]})
        seeds = {
            "episodes": [
                {"episode_index": r["episode_index"], "task": r["task"], "seed": r["seed"], **r["extra"]}
                for r in self._records
            ]
        }
        write_json_atomic(self.root / fmt.SEEDS_FILE, seeds)
        write_json_atomic(meta / "info.json", self._info(tasks))
        metadata = [meta / "tasks.parquet", episodes_path, meta / "stats.json", self.root / fmt.SEEDS_FILE]
        self._write_manifest([*metadata, meta / "info.json"])
        return self.root

    def _write_manifest(self, metadata: list[Path]) -> None:
        """`meta/pvi_checksums.json`: the size and sha256 of every data and video file (as their
        last commit records have them, recorded when written) and of the metadata just written,
        and the episode count they cover."""
        files: dict[str, dict] = {}
        for path, (_, entry) in self._committed_files().items():
            if "sha256" in entry and "file_bytes" in entry:
                files[self._relative(path)] = {"bytes": entry["file_bytes"], "sha256": entry["sha256"]}
            else:  # a record of an older writer: hash the file as it is now
                files[self._relative(path)] = {"bytes": path.stat().st_size, "sha256": file_sha256(path)}
        for path in metadata:
            files[self._relative(path)] = {"bytes": path.stat().st_size, "sha256": file_sha256(path)}
        manifest = {
            "episodes": len(self._records),
            "frames": self._records[-1]["dataset_to_index"],
            "files": dict(sorted(files.items())),
        }
        write_json_atomic(self.root / MANIFEST_FILE, manifest)

    def _relative(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def _info(self, tasks: list[str]) -> dict:
        """meta/info.json of the committed episodes."""
        total = self._records[-1]["dataset_to_index"]
        s = self.schema
        return {
            "codebase_version": fmt.V30,
            "robot_type": s.robot_type,
            "total_episodes": len(self._records),
            "total_frames": total,
            "total_tasks": len(tasks),
            "chunks_size": s.chunks_size,
            "data_files_size_in_mb": s.data_files_size_in_mb,
            "video_files_size_in_mb": s.video_files_size_in_mb,
            "fps": int(s.fps),
            "splits": {"train": f"0:{len(self._records)}"},
            "data_path": fmt.DATA_PATH_V30,
            "video_path": fmt.VIDEO_PATH_V30 if s.views else None,
            "features": self._features(),
        }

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
