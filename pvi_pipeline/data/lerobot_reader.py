"""Read LeRobot v3.0 and v2.1 datasets into `Episode`s, validating as it goes.

Each episode is located through the episode metadata (v3.0 `meta/episodes/*.parquet`, v2.1
`meta/episodes.jsonl` + path templates); its rows come from one parquet read and every camera's
frames from one sequential decode of the episode's time range (docs/reference/lerobot_format.md §4.2). Every problem
raises `DatasetError(file, episode, field, reason)`.

What is checked, and when:
- `open_dataset` (metadata only): info.json's totals against the episode metadata; info.json's
  fps against the first episode's row timestamps and its video streams' frame rate; and, when
  the writer left a checksum manifest (`meta/pvi_checksums.json`), every metadata file's sha256
  against it (a stale or edited metadata file is refused).
- `load_episode`: parquet page checksums (where the writer wrote them), columns, lengths, finite
  values, timestamps (increasing, at info.json's fps), video frames against rows; then, with a
  manifest, the sha256 of the episode's data and video files (hashed once per file version, see
  `checksums.py`), so bytes changed without breaking the format are refused too.
- `DatasetInfo.identity`: a hash of the content of every file the reader uses (each hashed once
  per version), so any changed byte gives another identity.
Datasets without a manifest (older writers, LeRobot's own) are read with every other check.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pvi_pipeline.data import lerobot_format as fmt
from pvi_pipeline.data.checksums import MANIFEST_FILE, content_hashes, read_manifest
from pvi_pipeline.data.episode import Episode
from pvi_pipeline.data.lerobot_format import DatasetError
from pvi_pipeline.data.video import VideoError, probe_video, read_video
from pvi_pipeline.schemas.keys import ACTION, IMAGE_PREFIX, OBS_ENV_STATE, OBS_STATE

# LeRobot's default tolerance between a row's timestamp and its video frame's.
TOLERANCE_S = 1e-4
# Relative difference between info.json's fps and the rate of the timestamps / video streams
# that is still the same rate (float32 timestamps are far more exact than this).
FPS_TOLERANCE = 0.01


@dataclass
class EpisodeLocation:
    """Where one episode's rows and frames live. videos: key -> (path, from_s, to_s or None)."""

    index: int
    length: int
    tasks: list[str]
    data_path: Path
    videos: dict[str, tuple[Path, float, float | None]]


@dataclass
class DatasetInfo:
    """An opened dataset: metadata only, nothing decoded.

    views are camera names (feature key without `observation.images.`), in info.json order.
    seeds maps episode index -> the sim seed that produced it (from `meta/pvi_seeds.json`, when
    the dataset was written by `pvi-pipeline demos`).
    """

    root: Path
    version: str
    fps: float
    episodes: list[int]
    tasks: dict[int, str]
    views: list[str]
    num_frames: int
    features: dict = field(default_factory=dict, repr=False)
    locations: dict[int, EpisodeLocation] = field(default_factory=dict, repr=False)
    seeds: dict[int, int] = field(default_factory=dict, repr=False)
    info: dict = field(default_factory=dict, repr=False)  # meta/info.json as read
    # meta/pvi_checksums.json (the writer's sha256 of every file), None when there is none
    manifest: dict | None = field(default=None, repr=False)
    _identity: str | None = field(default=None, repr=False)

    @property
    def identity(self) -> str:
        """Content hash of every file the reader uses (see `_identity`); computed on first use,
        each file hashed once per version (`checksums.content_hashes`)."""
        if self._identity is None:
            self._identity = _identity(self)
        return self._identity

    def video_key(self, view: str) -> str:
        return self._view_keys()[view]

    def _view_keys(self) -> dict[str, str]:
        keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        return {k.removeprefix(IMAGE_PREFIX): k for k in keys}

    @property
    def lengths(self) -> dict[int, int]:
        return {i: loc.length for i, loc in self.locations.items()}

    @property
    def env_state_dim(self) -> int:
        """Width E of `observation.environment_state`; 0 when the dataset has none."""
        return _feature_dim(self.features, OBS_ENV_STATE)

    @property
    def env_state_names(self) -> list[str]:
        """One name per environment_state dimension (as info.json lists them), or []."""
        names = self.features.get(OBS_ENV_STATE, {}).get("names")
        return [str(n) for n in names] if isinstance(names, list) else []


def _feature_dim(features: dict, key: str) -> int:
    return int(features.get(key, {}).get("shape", [0])[0])


# ---------------------------------------------------------------------------- open


def _read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DatasetError(
            path, None, "info.json", "missing: not a LeRobot dataset (or its writer never finalized)"
        )
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(path, None, "info.json", f"invalid JSON ({err})") from err
    for key in ("codebase_version", "fps", "features"):
        if key not in info:
            raise DatasetError(path, None, key, "missing from info.json")
    return info


def _read_jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise DatasetError(path, None, path.name, "missing")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _tasks_v30(root: Path) -> dict[int, str]:
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        raise DatasetError(path, None, "tasks", "missing")
    try:
        table = pq.read_table(path, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(path, None, "tasks", f"cannot read parquet ({err})") from err
    names = table.column_names
    # The task string is the pandas index: a column named "task" or "__index_level_0__".
    task_col = "task" if "task" in names else next((n for n in names if n.startswith("__index_level")), None)
    if task_col is None or "task_index" not in names:
        raise DatasetError(path, None, "task_index", f"expected columns task/task_index, found {names}")
    return dict(zip(table.column("task_index").to_pylist(), table.column(task_col).to_pylist(), strict=True))


def _locations_v30(root: Path, info: dict, video_keys: list[str]) -> dict[int, EpisodeLocation]:
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise DatasetError(root / "meta" / "episodes", None, "episodes", "no episode metadata parquet files")
    locs: dict[int, EpisodeLocation] = {}
    for path in files:
        try:
            schema = pq.read_schema(path)
        except (pa.ArrowException, OSError) as err:
            raise DatasetError(path, None, "episodes", f"cannot read parquet ({err})") from err
        cols = [c for c in schema.names if not c.startswith("stats/")]
        need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        need += [
            f"videos/{k}/{c}"
            for k in video_keys
            for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
        ]
        for col in need:
            if col not in cols:
                raise DatasetError(path, None, col, "column missing from episode metadata")
        try:
            rows = pq.read_table(path, columns=cols, page_checksum_verification=True).to_pylist()
        except (pa.ArrowException, OSError) as err:
            raise DatasetError(path, None, "episodes", f"cannot read parquet ({err})") from err
        for row in rows:
            ep = int(row["episode_index"])
            data = root / info["data_path"].format(
                chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
            )
            videos = {}
            for k in video_keys:
                vpath = root / info["video_path"].format(
                    video_key=k,
                    chunk_index=row[f"videos/{k}/chunk_index"],
                    file_index=row[f"videos/{k}/file_index"],
                )
                videos[k] = (
                    vpath,
                    float(row[f"videos/{k}/from_timestamp"]),
                    float(row[f"videos/{k}/to_timestamp"]),
                )
            locs[ep] = EpisodeLocation(ep, int(row["length"]), list(row.get("tasks") or []), data, videos)
    return locs


def _locations_v21(root: Path, info: dict, video_keys: list[str]) -> dict[int, EpisodeLocation]:
    chunks = int(info.get("chunks_size", fmt.CHUNKS_SIZE))
    locs: dict[int, EpisodeLocation] = {}
    for row in _read_jsonl(root / "meta" / "episodes.jsonl"):
        ep = int(row["episode_index"])
        chunk = ep // chunks
        data = root / info["data_path"].format(episode_chunk=chunk, episode_index=ep)
        videos = {
            k: (
                root / info["video_path"].format(episode_chunk=chunk, video_key=k, episode_index=ep),
                0.0,
                None,
            )
            for k in video_keys
        }
        locs[ep] = EpisodeLocation(ep, int(row["length"]), list(row.get("tasks") or []), data, videos)
    return locs


def _metadata_files(root: Path, version: str) -> list[Path]:
    """The metadata files the reader uses (all that exist), in a fixed order."""
    meta = root / "meta"
    if version == fmt.V30:
        files = [meta / "info.json", meta / "tasks.parquet", *sorted((meta / "episodes").glob("*/*.parquet"))]
    else:
        files = [meta / "info.json", meta / "tasks.jsonl", meta / "episodes.jsonl"]
    return [p for p in [*files, root / fmt.SEEDS_FILE] if p.is_file()]


def _episode_files(loc: EpisodeLocation) -> list[tuple[Path, str]]:
    """(file, field) of every file holding part of an episode: its data parquet and its mp4s."""
    return [(loc.data_path, "data"), *((v[0], key) for key, v in loc.videos.items())]


def _changed(path: Path, episode: int | None, field: str | None) -> DatasetError:
    return DatasetError(
        path,
        episode,
        field,
        f"content differs from the sha256 its writer recorded in {MANIFEST_FILE}: the file is "
        "corrupt or was changed after the writer finished. If the writer was interrupted, re-run it "
        "(it rebuilds the metadata); to accept a deliberate change, delete that manifest",
    )


def _check_manifest(
    info: DatasetInfo, files: list[tuple[Path, int | None, str | None]], hashes: dict
) -> None:
    """Each (file, episode, field) whose manifest entry disagrees with its hash: DatasetError."""
    recorded = info.manifest["files"] if info.manifest else {}
    for path, episode, name in files:
        want = recorded.get(path.relative_to(info.root).as_posix())
        if want is None:
            continue
        if path not in hashes:
            raise DatasetError(path, episode, name, f"missing (listed in {MANIFEST_FILE})")
        if hashes[path] != want.get("sha256"):
            raise _changed(path, episode, name)


def _identity(info: DatasetInfo) -> str:
    """sha256 (16 hex digits) over the content of every file the reader uses: metadata, data
    parquets and mp4s, each by its path inside the dataset (so a copy elsewhere keeps it).

    A changed byte anywhere changes it, so a cache built from other content is not reused. It
    does not refuse a corrupt file: that is each episode's load (`verify_episode_files`), so
    one damaged file fails only the episodes it holds."""
    root = info.root
    streams = dict.fromkeys(p for ep in sorted(info.locations) for p, _ in _episode_files(info.locations[ep]))
    files = [*_metadata_files(root, info.version), *streams]
    hashes = content_hashes(root, files)
    entries = [[p.relative_to(root).as_posix(), hashes.get(p)] for p in files]
    return hashlib.sha256(json.dumps(entries).encode()).hexdigest()[:16]


def verify_episode_files(info: DatasetInfo, episode_index: int) -> None:
    """The episode's data parquet and mp4s against the sha256 the writer recorded (a no-op for
    datasets without a manifest); a DatasetError names the file, the episode and the field.
    Each file is hashed once per version (`checksums.content_hashes`), then it costs a stat."""
    if info.manifest is None:
        return
    files = _episode_files(info.locations[episode_index])
    hashes = content_hashes(info.root, [p for p, _ in files])
    _check_manifest(info, [(p, episode_index, name) for p, name in files], hashes)


def _check_totals(root: Path, info: dict, locs: dict[int, EpisodeLocation]) -> None:
    """info.json's total_episodes / total_frames against the episode metadata."""
    path = root / "meta" / "info.json"
    listed = {"total_episodes": len(locs), "total_frames": sum(loc.length for loc in locs.values())}
    for key, value in listed.items():
        said = info.get(key)
        if isinstance(said, int) and said != value:
            raise DatasetError(
                path,
                None,
                key,
                f"says {said}, the episode metadata gives {value}: the metadata is stale or edited "
                "(a writer interrupted while finalizing: re-run it)",
            )


def _check_rate(fps: float, timestamp: np.ndarray, path: Path, episode: int) -> None:
    """The rows' rate (1 / median timestamp step) must be info.json's fps."""
    if len(timestamp) < 2:
        return
    step = float(np.median(np.diff(np.asarray(timestamp, dtype=np.float64))))
    if step <= 0:
        return  # not increasing: load_episode says so
    rate = 1.0 / step
    if abs(rate - fps) > FPS_TOLERANCE * fps:
        raise DatasetError(
            path,
            episode,
            "timestamp",
            f"rows are {rate:.4g} fps (timestamp step {step:.6g} s) but meta/info.json says fps "
            f"{fps:g}; correct info.json's fps or the timestamps",
        )


def _check_video_rate(fps: float, path: Path, episode: int, key: str) -> None:
    """A video stream's average frame rate must be info.json's fps (unknown rate: not checked)."""
    try:
        rate = probe_video(path)["fps"]
    except VideoError:
        return  # unreadable: load_episode names the problem
    if rate and abs(rate - fps) > FPS_TOLERANCE * fps:
        raise DatasetError(
            path, episode, key, f"video stream is {rate:.4g} fps but meta/info.json says fps {fps:g}"
        )


def _first_episode_timestamps(loc: EpisodeLocation) -> np.ndarray | None:
    """The first episode's timestamps, or None when they cannot be read (load_episode says why)."""
    try:
        names = pq.read_schema(loc.data_path).names
        if "timestamp" not in names:
            return None
        filters = [("episode_index", "=", loc.index)] if "episode_index" in names else None
        table = pq.read_table(
            loc.data_path, columns=["timestamp"], filters=filters, page_checksum_verification=True
        )
    except (pa.ArrowException, OSError):
        return None
    return table.column("timestamp").to_numpy()


def _check_fps(info: DatasetInfo) -> None:
    """info.json's fps against the first episode's timestamps and video streams (every other
    episode's timestamps are checked when it is loaded)."""
    if not info.episodes:
        return
    loc = info.locations[info.episodes[0]]
    timestamp = _first_episode_timestamps(loc)
    if timestamp is not None:
        _check_rate(info.fps, np.sort(timestamp), loc.data_path, loc.index)
    for key, (path, _, _) in loc.videos.items():
        if path.is_file():
            _check_video_rate(info.fps, path, loc.index, key)


def _check_metadata(info: DatasetInfo) -> None:
    """With a manifest: every metadata file the reader uses is the one the writer recorded."""
    if info.manifest is None:
        return
    files = _metadata_files(info.root, info.version)
    hashes = content_hashes(info.root, files, persist=False)  # small files; opening writes nothing
    _check_manifest(info, [(p, None, None) for p in files], hashes)


def open_dataset(path: str | Path) -> DatasetInfo:
    """Open a v3.0 or v2.1 LeRobot dataset folder: metadata only, nothing decoded."""
    if isinstance(path, DatasetInfo):
        return path
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(root, None, None, "dataset folder not found")
    info = _read_info(root)
    version = str(info["codebase_version"])
    features = info["features"]
    video_keys = [k for k, f in features.items() if f.get("dtype") == "video"]
    if version == "v3.0":
        tasks = _tasks_v30(root)
        locs = _locations_v30(root, info, video_keys)
    elif version in ("v2.0", "v2.1"):
        tasks = {int(r["task_index"]): r["task"] for r in _read_jsonl(root / "meta" / "tasks.jsonl")}
        locs = _locations_v21(root, info, video_keys)
    else:
        raise DatasetError(
            root / "meta" / "info.json",
            None,
            "codebase_version",
            f"unsupported version {version!r} (this reader knows v2.0, v2.1 and v3.0)",
        )
    seeds: dict[int, int] = {}
    seeds_path = root / fmt.SEEDS_FILE
    if seeds_path.is_file():
        for row in json.loads(seeds_path.read_text()).get("episodes", []):
            if row.get("seed") is not None:
                seeds[int(row["episode_index"])] = int(row["seed"])
    fps = float(info["fps"])
    if not np.isfinite(fps) or fps <= 0:
        raise DatasetError(root / "meta" / "info.json", None, "fps", f"must be > 0, got {fps}")
    _check_totals(root, info, locs)
    opened = DatasetInfo(
        root=root,
        version=version,
        fps=fps,
        episodes=sorted(locs),
        tasks=tasks,
        views=[k.removeprefix(IMAGE_PREFIX) for k in video_keys],
        num_frames=sum(loc.length for loc in locs.values()),
        features=features,
        locations=locs,
        seeds=seeds,
        info=info,
        manifest=read_manifest(root),
    )
    _check_fps(opened)
    _check_metadata(opened)
    return opened


# ---------------------------------------------------------------------------- load


def _vector(table: pa.Table, name: str, dim: int, path: Path, ep: int) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if (
        pa.types.is_fixed_size_list(col.type)
        or pa.types.is_list(col.type)
        or pa.types.is_large_list(col.type)
    ):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        if len(flat) != len(col) * dim:
            raise DatasetError(path, ep, name, f"rows are not all of length {dim} (feature shape [{dim}])")
        arr = flat.reshape(len(col), dim)
    else:
        if dim != 1:
            raise DatasetError(path, ep, name, f"scalar column but feature shape is [{dim}]")
        arr = col.to_numpy(zero_copy_only=False).reshape(-1, 1)
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr))[0][0])
        raise DatasetError(path, ep, name, f"NaN or inf at frame {bad}")
    return arr


def _read_rows(info: DatasetInfo, loc: EpisodeLocation) -> pa.Table:
    path = loc.data_path
    if not path.is_file():
        raise DatasetError(path, loc.index, "data", "data parquet file not found")
    try:
        names = pq.read_schema(path).names
        for col in (OBS_STATE, ACTION, "timestamp"):
            if col not in names:
                raise DatasetError(path, loc.index, col, f"column missing from data parquet (has {names})")
        # page_checksum_verification: the CRC of every page read (files written with them)
        filters = [("episode_index", "=", loc.index)] if "episode_index" in names else None
        table = pq.read_table(path, filters=filters, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(path, loc.index, "data", f"cannot read parquet ({err})") from err
    if "frame_index" in table.column_names:
        table = table.sort_by("frame_index")
    return table


def load_episode(
    path: str | Path | DatasetInfo, episode_index: int, tolerance_s: float = TOLERANCE_S
) -> Episode:
    """Load one episode: rows from its parquet, every view's frames decoded once (one pass each).

    Checks: columns present, lengths (rows vs metadata vs frames, state vs action), finite
    state/action (and environment_state when info.json declares it), strictly increasing
    timestamps, each frame's video time within `tolerance_s` of its row's timestamp.
    """
    info = open_dataset(path)
    if episode_index not in info.locations:
        raise DatasetError(
            info.root, episode_index, "episode_index", f"no such episode (dataset has {len(info.episodes)})"
        )
    loc = info.locations[episode_index]
    table = _read_rows(info, loc)
    dpath, ep = loc.data_path, loc.index
    n = table.num_rows
    if n == 0:
        raise DatasetError(dpath, ep, "episode_index", "no rows for this episode")
    if n != loc.length:
        raise DatasetError(dpath, ep, "length", f"{n} rows but episode metadata says length {loc.length}")

    state = _vector(table, OBS_STATE, _feature_dim(info.features, OBS_STATE), dpath, ep)
    action = _vector(table, ACTION, _feature_dim(info.features, ACTION), dpath, ep)
    env_state = None
    if OBS_ENV_STATE in info.features:  # optional (low-dim mode); checked like state when declared
        if OBS_ENV_STATE not in table.column_names:
            raise DatasetError(dpath, ep, OBS_ENV_STATE, "in info.json features but not in the data parquet")
        env_state = _vector(table, OBS_ENV_STATE, info.env_state_dim, dpath, ep)
    if len(state) != len(action):  # unreachable with one table; kept for clarity of the contract
        raise DatasetError(dpath, ep, ACTION, f"{len(action)} actions for {len(state)} states")
    timestamp = table.column("timestamp").to_numpy().astype(np.float32)
    if not np.isfinite(timestamp).all():
        raise DatasetError(dpath, ep, "timestamp", "NaN or inf")
    steps = np.diff(timestamp.astype(np.float64))
    if (steps <= 0).any():
        bad = int(np.argmax(steps <= 0)) + 1
        raise DatasetError(dpath, ep, "timestamp", f"not strictly increasing at frame {bad}")
    _check_rate(info.fps, timestamp, dpath, ep)

    task_index = int(table.column("task_index")[0].as_py()) if "task_index" in table.column_names else 0
    if info.tasks and task_index not in info.tasks:
        raise DatasetError(
            dpath, ep, "task_index", f"{task_index} is not in the dataset's task table {sorted(info.tasks)}"
        )
    task = info.tasks.get(task_index, loc.tasks[0] if loc.tasks else "")

    frames: dict[str, np.ndarray] = {}
    for view, key in info._view_keys().items():
        vpath, from_s, to_s = loc.videos[key]
        if not vpath.is_file():
            raise DatasetError(vpath, ep, key, "video file not found")
        try:
            video = read_video(vpath, from_s, to_s, tolerance_s)
        except VideoError as err:
            raise DatasetError(vpath, ep, key, f"corrupt or truncated video: {err.reason}") from err
        if len(video.frames) != n:
            raise DatasetError(
                vpath, ep, key, f"{len(video.frames)} video frames but {n} parquet rows (truncated video?)"
            )
        drift = np.abs((video.timestamps - from_s) - timestamp.astype(np.float64))
        if drift.max() > tolerance_s:
            bad = int(np.argmax(drift))
            raise DatasetError(
                vpath,
                ep,
                key,
                f"frame {bad} is {drift[bad]:.6f} s from its row timestamp (tolerance {tolerance_s})",
            )
        shape = info.features[key].get("shape")
        if shape and list(video.frames.shape[1:]) != [int(s) for s in shape]:
            raise DatasetError(
                vpath, ep, key, f"frames are {list(video.frames.shape[1:])}, info.json says {shape}"
            )
        frames[view] = video.frames
    verify_episode_files(info, ep)  # last: a file that breaks the format has its own message above

    return Episode(
        index=ep,
        task=task,
        fps=info.fps,
        frames=frames,
        state=state,
        action=action,
        timestamp=timestamp,
        task_index=task_index,
        source=str(info.root),
        env_state=env_state,
    )


def iter_episodes(path: str | Path | DatasetInfo, episodes: list[int] | None = None) -> Iterator[Episode]:
    """Yield `load_episode` for each episode (all, in index order, by default)."""
    info = open_dataset(path)
    for ep in info.episodes if episodes is None else episodes:
        yield load_episode(info, ep)
