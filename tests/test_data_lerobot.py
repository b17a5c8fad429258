"""LeRobot v3.0 writer + v3.0/v2.1 reader: round trip, resume, identity, validation errors.

The writer's default layout packs episodes into shared files (tests/test_data_packed.py covers
rollover and crash recovery); the reader-error tests use the one-file-per-episode layout
(`packed=False`) so that damaging one file damages one episode.
"""

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pvi_pipeline.data import video
from pvi_pipeline.data.lerobot import DatasetError, LeRobotWriter, iter_episodes, load_episode, open_dataset
from pvi_pipeline.data.lerobot_format import tasks_table, vector_array
from pvi_pipeline.data.stats import aggregate_stats, compute_stats
from pvi_pipeline.data.synthetic import random_episode, smooth_frames
from pvi_pipeline.data.video import write_video
from pvi_pipeline.errors import UserError

VIEWS = ["cam_high", "cam_left_wrist"]
SIZE = (32, 48)
FPS = 50
MEAN_ABS_TOL = 6.0  # libx264 crf 18 yuv420p at 32x48, see test_data_video.py


def _write(root, lengths=(20, 23, 17), tasks=("pick", "place", "pick"), **layout):
    written = []
    with LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE, **layout) as w:
        for e, (n, task) in enumerate(zip(lengths, tasks, strict=True)):
            frames, state, action = random_episode(n, VIEWS, SIZE, seed=e)
            w.add_episode(frames, state, action, task=task, seed=1000 + e)
            written.append((frames, state, action, task))
    return written


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "demo"
    return root, _write(root)


@pytest.fixture(scope="module")
def per_episode(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "per_episode"
    return root, _write(root, packed=False)


def _copy(dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(dataset[0], root)
    return root


@pytest.mark.parametrize("layout", ["dataset", "per_episode"])
def test_round_trip(layout, request):
    root, written = request.getfixturevalue(layout)
    info = open_dataset(root)
    assert info.version == "v3.0" and info.fps == FPS
    assert info.episodes == [0, 1, 2] and info.views == VIEWS
    assert info.tasks == {0: "pick", 1: "place"}
    assert info.num_frames == 60
    assert info.seeds == {0: 1000, 1: 1001, 2: 1002}
    for ep, (frames, state, action, task) in zip(iter_episodes(info), written, strict=True):
        np.testing.assert_array_equal(ep.state, state)  # exact
        np.testing.assert_array_equal(ep.action, action)
        np.testing.assert_array_equal(ep.timestamp, (np.arange(len(state)) / FPS).astype(np.float32))
        assert ep.task == task and ep.fps == FPS and ep.views == VIEWS
        for v in VIEWS:
            assert ep.frames[v].shape == frames[v].shape
            assert np.abs(ep.frames[v].astype(int) - frames[v]).mean() < MEAN_ABS_TOL
    assert load_episode(root, 1).task_index == 1


def test_metadata_files(dataset):
    root, written = dataset
    info = json.loads((root / "meta/info.json").read_text())
    assert info["total_episodes"] == 3 and info["total_frames"] == 60 and info["total_tasks"] == 2
    assert info["features"]["observation.images.cam_high"]["info"]["video.codec"] == "h264"
    assert info["features"]["observation.images.cam_high"]["shape"] == [*SIZE, 3]
    sizes = info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]
    assert sizes == (1000, 100, 200)  # LeRobot's defaults
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in eps] == [0, 20, 43]
    assert [e["dataset_to_index"] for e in eps] == [20, 43, 60]
    # packed: all three episodes in data file 0 and in video file 0 of each camera, back to back
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, 0)] * 3
    assert eps[1]["videos/observation.images.cam_high/from_timestamp"] == 20 / FPS
    assert eps[1]["videos/observation.images.cam_high/to_timestamp"] == 43 / FPS
    assert sorted(p.name for p in root.glob("data/*/*")) == ["file-000.parquet"]
    rows = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert rows.column("index").to_pylist() == list(range(60))
    assert rows.column("episode_index").to_pylist() == [0] * 20 + [1] * 23 + [2] * 17
    assert pq.ParquetFile(root / "data/chunk-000/file-000.parquet").num_row_groups == 3  # one per episode
    assert pa.types.is_fixed_size_list(rows.schema.field("observation.state").type)
    stats = json.loads((root / "meta/stats.json").read_text())
    all_state = np.concatenate([w[1] for w in written])
    np.testing.assert_allclose(
        stats["observation.state"]["mean"], compute_stats(all_state)["mean"], rtol=1e-6
    )
    assert stats["observation.state"]["min"] == compute_stats(all_state)["min"]
    assert np.asarray(stats["observation.images.cam_high"]["mean"]).shape == (3, 1, 1)
    assert np.asarray(stats["observation.images.cam_high"]["q50"]).shape == (3, 1, 1)
    assert stats["index"]["max"] == [59.0] and stats["episode_index"]["count"] == [60]
    keys = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert all(set(v) == keys for v in stats.values())
    pd = pytest.importorskip("pandas")
    tasks = pd.read_parquet(root / "meta/tasks.parquet")  # how LeRobot reads it: index = task string
    assert list(tasks.index) == ["pick", "place"] and tasks.loc["place", "task_index"] == 1


def test_per_episode_layout_option(per_episode):
    root, _ = per_episode
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, 0), (0, 1), (0, 2)]
    key = "observation.images.cam_high"
    assert [e[f"videos/{key}/file_index"] for e in eps] == [0, 1, 2]
    assert [e[f"videos/{key}/from_timestamp"] for e in eps] == [0.0] * 3
    assert eps[1][f"videos/{key}/to_timestamp"] == 23 / FPS
    rows = pq.read_table(root / "data/chunk-000/file-001.parquet")
    assert rows.column("index").to_pylist() == list(range(20, 43))
    assert json.loads((root / "meta/pvi_writer.json").read_text())["packed"] is False


@pytest.mark.parametrize("layout", ["dataset", "per_episode"])
def test_each_frame_decoded_once_per_episode(layout, request):
    root, written = request.getfixturevalue(layout)
    info = open_dataset(root)
    video.DECODE_COUNTS.clear()
    ep = load_episode(info, 1)
    paths = [str(info.locations[1].videos[f"observation.images.{v}"][0]) for v in VIEWS]
    assert {p: video.DECODE_COUNTS[p] for p in paths} == {p: len(ep) for p in paths}
    assert sum(video.DECODE_COUNTS.values()) == len(VIEWS) * len(ep)


def test_identity_is_stable_and_content_based(dataset, tmp_path):
    root, _ = dataset
    ident = open_dataset(root).identity
    assert open_dataset(root).identity == ident
    copy = _copy(dataset, tmp_path)
    assert open_dataset(copy).identity == ident  # location-independent
    frames, state, action = random_episode(10, VIEWS, SIZE, seed=9)
    with LeRobotWriter(copy, fps=FPS, views=VIEWS, image_size=SIZE) as w:
        w.add_episode(frames, state, action, task="pick")
    assert open_dataset(copy).identity != ident


def test_resume_after_interruption_has_no_duplicates(tmp_path):
    root = tmp_path / "ds"
    episodes = [random_episode(12 + e, VIEWS, SIZE, seed=e) for e in range(4)]
    with LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE) as w:
        for e in range(2):
            w.add_episode(*episodes[e], task="t", seed=e)
        # Killed while writing episode 2: its video reached disk, its parquet and commit did not.
        stray = root / "videos/observation.images.cam_high/chunk-000/file-002.mp4"
        write_video(stray, smooth_frames(5, *SIZE), FPS)
    assert open_dataset(root).episodes == [0, 1]
    assert not stray.exists()  # removed on finalize: LeRobot globs every file under data/ and videos/
    with LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE) as w:
        assert w.num_episodes == 2
        for e in range(w.num_episodes, 4):
            w.add_episode(*episodes[e], task="t", seed=e)
    info = open_dataset(root)
    assert info.episodes == [0, 1, 2, 3] and info.seeds == {0: 0, 1: 1, 2: 2, 3: 3}
    for e, ep in enumerate(iter_episodes(info)):
        np.testing.assert_array_equal(ep.state, episodes[e][1])
    index = np.concatenate(
        [pq.read_table(p).column("index").to_numpy() for p in sorted(root.glob("data/*/*.parquet"))]
    )
    np.testing.assert_array_equal(index, np.arange(info.num_frames))


def test_resume_with_other_schema_or_without_resume_is_refused(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    with pytest.raises(UserError, match="different schema"):
        LeRobotWriter(root, fps=30, views=VIEWS, image_size=SIZE)
    with pytest.raises(UserError, match="resume"):
        LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE, resume=False)


def test_second_writer_on_same_folder_is_refused(tmp_path):
    with LeRobotWriter(tmp_path / "ds", fps=FPS, views=VIEWS, image_size=SIZE):
        with pytest.raises(UserError, match="another"):
            LeRobotWriter(tmp_path / "ds", fps=FPS, views=VIEWS, image_size=SIZE)
    LeRobotWriter(tmp_path / "ds", fps=FPS, views=VIEWS, image_size=SIZE).close()  # free again


def test_writer_refuses_foreign_dataset(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    shutil.rmtree(root / "meta/pvi_commits")  # now it looks like a dataset lerobot wrote
    with pytest.raises(UserError, match="not written by LeRobotWriter"):
        LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE)
    assert open_dataset(root).episodes == [0, 1, 2]  # untouched


def test_writer_rejects_bad_episodes(tmp_path):
    w = LeRobotWriter(tmp_path / "ds", fps=FPS, views=VIEWS, image_size=SIZE)
    frames, state, action = random_episode(10, VIEWS, SIZE)
    with pytest.raises(DatasetError) as err:
        w.add_episode(frames, state, action[:9], task="t")
    assert err.value.field == "action" and err.value.episode == 0
    bad = state.copy()
    bad[3, 2] = np.nan
    with pytest.raises(DatasetError, match="NaN") as err:
        w.add_episode(frames, bad, action, task="t")
    assert err.value.field == "observation.state"
    with pytest.raises(DatasetError) as err:
        w.add_episode({**frames, "cam_high": frames["cam_high"][:9]}, state, action, task="t")
    assert err.value.field == "observation.images.cam_high"
    assert w.num_episodes == 0
    w.close()


ENV_NAMES = ["box.x", "box.y", "button.depth"]


def test_environment_state_round_trip_features_and_stats(dataset, tmp_path):
    root = tmp_path / "env"
    written = []
    with LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE, env_state_names=ENV_NAMES) as w:
        for e, n in enumerate((12, 9)):
            frames, state, action = random_episode(n, VIEWS, SIZE, seed=e)
            env = np.random.default_rng(e).normal(size=(n, 3)).astype(np.float32)
            w.add_episode(frames, state, action, task="t", env_state=env)
            written.append(env)
        with pytest.raises(DatasetError) as err:  # the schema has it: every episode must give it
            w.add_episode(frames, state, action, task="t")
        assert err.value.field == "observation.environment_state"
    info = json.loads((root / "meta/info.json").read_text())
    assert info["features"]["observation.environment_state"] == {
        "dtype": "float32", "shape": [3], "names": ENV_NAMES, "fps": FPS
    }  # fmt: skip
    stats = json.loads((root / "meta/stats.json").read_text())["observation.environment_state"]
    # LeRobot's aggregate of the per-episode stats: min/max exact over all frames
    assert stats == aggregate_stats([compute_stats(e) for e in written])
    exact = compute_stats(np.concatenate(written))
    assert stats["min"] == exact["min"] and stats["max"] == exact["max"]
    np.testing.assert_allclose(stats["mean"], exact["mean"], rtol=1e-12)
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet")
    assert eps.column("stats/observation.environment_state/max").to_pylist()[1] == written[1].max(0).tolist()
    opened = open_dataset(root)
    assert opened.env_state_dim == 3 and opened.env_state_names == ENV_NAMES
    for e, ep in enumerate(iter_episodes(opened)):
        assert np.array_equal(ep.env_state, written[e])
    # a dataset without the feature: nothing of it anywhere, episodes read with env_state None
    plain_root, _ = dataset
    assert (
        "observation.environment_state"
        not in json.loads((plain_root / "meta/info.json").read_text())["features"]
    )
    assert open_dataset(plain_root).env_state_dim == 0 and load_episode(plain_root, 0).env_state is None
    assert "env_state_names" not in json.loads((plain_root / "meta/pvi_writer.json").read_text())


def test_environment_state_schema_is_part_of_resume(dataset, tmp_path):
    root = _copy(dataset, tmp_path)
    with pytest.raises(UserError, match="different schema"):  # episodes without it cannot gain it
        LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE, env_state_names=ENV_NAMES)
    with LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE) as w:  # the same schema resumes
        frames, state, action = random_episode(6, VIEWS, SIZE, seed=5)
        with pytest.raises(DatasetError, match="no env_state_names"):
            w.add_episode(frames, state, action, task="t", env_state=np.zeros((6, 3), np.float32))
        w.add_episode(frames, state, action, task="t", env_state=np.zeros((6, 0), np.float32))
    assert open_dataset(root).episodes == [0, 1, 2, 3]


def test_error_declared_environment_state_missing_from_parquet(tmp_path):
    root = tmp_path / "env"
    with LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE, env_state_names=ENV_NAMES) as w:
        frames, state, action = random_episode(8, VIEWS, SIZE)
        w.add_episode(frames, state, action, task="t", env_state=np.zeros((8, 3), np.float32))
    path = _rewrite_data(root, 0, lambda t: t.drop(["observation.environment_state"]))
    _expect(root, 0, "observation.environment_state", path)


# ---------------------------------------------------------------------------- reader errors


def _rewrite_data(root, episode, edit):
    path = root / f"data/chunk-000/file-{episode:03d}.parquet"
    pq.write_table(edit(pq.read_table(path)), path)
    return path


def _expect(root, episode, field, file):
    with pytest.raises(DatasetError) as err:
        load_episode(root, episode)
    e = err.value
    assert (e.episode, e.field) == (episode, field)
    assert e.file == str(file)
    assert str(file) in str(e) and field in str(e) and f"episode {episode}" in str(e)
    return e


def test_error_truncated_mp4(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)
    path = root / "videos/observation.images.cam_left_wrist/chunk-000/file-001.mp4"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    _expect(root, 1, "observation.images.cam_left_wrist", path)
    load_episode(root, 0)  # the other episodes still load


def test_error_missing_video(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)
    path = root / "videos/observation.images.cam_high/chunk-000/file-002.mp4"
    path.unlink()
    assert "not found" in str(_expect(root, 2, "observation.images.cam_high", path))


def test_error_missing_column(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)
    path = _rewrite_data(root, 0, lambda t: t.drop_columns(["action"]))
    assert "missing" in str(_expect(root, 0, "action", path))


def test_error_rows_vs_metadata_length(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)
    path = _rewrite_data(root, 1, lambda t: t.slice(0, t.num_rows - 2))
    _expect(root, 1, "length", path)


def test_error_video_frames_vs_rows(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)
    path = root / "videos/observation.images.cam_high/chunk-000/file-000.mp4"
    write_video(path, smooth_frames(15, *SIZE), FPS)  # episode 0 has 20 rows
    assert "15 video frames but 20" in str(_expect(root, 0, "observation.images.cam_high", path))


def test_error_nan_state(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)

    def poison(t):
        state = np.stack(t.column("observation.state").to_pylist()).astype(np.float32)
        state[4, 0] = np.inf
        return t.set_column(
            t.schema.get_field_index("observation.state"), "observation.state", vector_array(state, 14)
        )

    path = _rewrite_data(root, 2, poison)
    assert "frame 4" in str(_expect(root, 2, "observation.state", path))


def test_error_non_monotonic_timestamps(per_episode, tmp_path):
    root = _copy(per_episode, tmp_path)

    def swap(t):
        ts = t.column("timestamp").to_numpy().copy()
        ts[[5, 6]] = ts[[6, 5]]
        return t.set_column(t.schema.get_field_index("timestamp"), "timestamp", pa.array(ts))

    path = _rewrite_data(root, 0, swap)
    assert "increasing" in str(_expect(root, 0, "timestamp", path))


def test_error_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="info.json"):
        open_dataset(tmp_path)


# ---------------------------------------------------------------------------- other layouts


def _data_table(state, action, ep, start, task_index=0):
    n = len(state)
    fi = np.arange(n)
    return pa.table(
        {
            "observation.state": vector_array(state, 14),
            "action": vector_array(action, 14),
            "timestamp": pa.array((fi / FPS).astype(np.float32)),
            "frame_index": pa.array(fi),
            "episode_index": pa.array(np.full(n, ep)),
            "index": pa.array(start + fi),
            "task_index": pa.array(np.full(n, task_index)),
        }
    )


def _features():
    video_feat = {"dtype": "video", "shape": [*SIZE, 3], "names": ["height", "width", "channels"]}
    feats = {
        "observation.state": {"dtype": "float32", "shape": [14], "names": None},
        "action": {"dtype": "float32", "shape": [14], "names": None},
        "observation.images.cam_high": video_feat,
    }
    for k, dt in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ]:
        feats[k] = {"dtype": dt, "shape": [1], "names": None}
    return feats


def test_read_v21_layout(tmp_path):
    """A v2.1 dataset written by hand after docs/reference/lerobot_format.md §2.9: one parquet + one mp4 per episode."""
    root = tmp_path / "v21"
    eps = [random_episode(n, ["cam_high"], SIZE, seed=n) for n in (15, 18)]
    (root / "meta").mkdir(parents=True)
    info = {
        "codebase_version": "v2.1",
        "robot_type": "aloha",
        "total_episodes": 2,
        "total_frames": 33,
        "total_tasks": 2,
        "total_videos": 2,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": "0:2"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(),
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "meta/tasks.jsonl").write_text(
        '{"task_index": 0, "task": "fold"}\n{"task_index": 1, "task": "unfold"}\n'
    )
    (root / "meta/episodes.jsonl").write_text(
        '{"episode_index": 0, "tasks": ["fold"], "length": 15}\n{"episode_index": 1, "tasks": ["unfold"], "length": 18}\n'
    )
    (root / "meta/episodes_stats.jsonl").write_text("")
    start = 0
    for e, (frames, state, action) in enumerate(eps):
        (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(
            _data_table(state, action, e, start, task_index=e),
            root / f"data/chunk-000/episode_{e:06d}.parquet",
        )
        write_video(
            root / f"videos/chunk-000/observation.images.cam_high/episode_{e:06d}.mp4",
            frames["cam_high"],
            FPS,
        )
        start += len(state)
    ds = open_dataset(root)
    assert ds.version == "v2.1" and ds.episodes == [0, 1] and ds.tasks == {0: "fold", 1: "unfold"}
    assert ds.views == ["cam_high"] and ds.num_frames == 33
    for ep, (frames, state, action) in zip(iter_episodes(ds), eps, strict=True):
        np.testing.assert_array_equal(ep.state, state)
        np.testing.assert_array_equal(ep.action, action)
        assert np.abs(ep.frames["cam_high"].astype(int) - frames["cam_high"]).mean() < MEAN_ABS_TOL
    assert load_episode(ds, 1).task == "unfold"
    (root / "videos/chunk-000/observation.images.cam_high/episode_000001.mp4").unlink()
    with pytest.raises(DatasetError, match="episode_000001.mp4"):
        load_episode(root, 1)


def test_read_v30_with_episodes_concatenated_in_one_file(tmp_path):
    """The layout LeRobot itself writes: two episodes in one parquet and one mp4, located by
    from/to timestamps and index ranges."""
    root = tmp_path / "v30"
    eps = [random_episode(n, ["cam_high"], SIZE, seed=n) for n in (14, 11)]
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "aloha",
        "total_episodes": 2,
        "total_frames": 25,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": "0:2"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features(),
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(tasks_table(["stack"]), root / "meta/tasks.parquet")
    table = pa.concat_tables(
        [_data_table(eps[0][1], eps[0][2], 0, 0), _data_table(eps[1][1], eps[1][2], 1, 14)]
    )
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    key = "observation.images.cam_high"
    write_video(
        root / f"videos/{key}/chunk-000/file-000.mp4", np.concatenate([e[0]["cam_high"] for e in eps]), FPS
    )
    meta = pa.table(
        {
            "episode_index": [0, 1],
            "tasks": [["stack"], ["stack"]],
            "length": [14, 11],
            "data/chunk_index": [0, 0],
            "data/file_index": [0, 0],
            "dataset_from_index": [0, 14],
            "dataset_to_index": [14, 25],
            f"videos/{key}/chunk_index": [0, 0],
            f"videos/{key}/file_index": [0, 0],
            f"videos/{key}/from_timestamp": [0.0, 14 / FPS],
            f"videos/{key}/to_timestamp": [14 / FPS, 25 / FPS],
            "meta/episodes/chunk_index": [0, 0],
            "meta/episodes/file_index": [0, 0],
        }
    )
    pq.write_table(meta, root / "meta/episodes/chunk-000/file-000.parquet")
    for e, (frames, state, action) in enumerate(eps):
        ep = load_episode(root, e)
        np.testing.assert_array_equal(ep.state, state)
        np.testing.assert_array_equal(ep.action, action)
        assert len(ep.frames["cam_high"]) == len(state)
        assert np.abs(ep.frames["cam_high"].astype(int) - frames["cam_high"]).mean() < MEAN_ABS_TOL
        assert ep.task == "stack"


def test_one_writer_per_dataset_and_no_lock_left_behind(tmp_path):
    from pvi_pipeline.data.lerobot import DatasetSchema, LeRobotWriter
    from pvi_pipeline.errors import UserError
    from pvi_pipeline.schemas.keys import VIEWS

    schema = DatasetSchema(fps=50, views=list(VIEWS), image_size=(32, 48))
    with LeRobotWriter(tmp_path / "ds", schema):
        assert (tmp_path / "ds" / "meta" / "pvi_writer.lock").exists()
        with pytest.raises(UserError, match="another LeRobotWriter"):
            LeRobotWriter(tmp_path / "ds", schema)
    assert not (tmp_path / "ds" / "meta" / "pvi_writer.lock").exists()
    with LeRobotWriter(tmp_path / "ds", schema):  # the folder can be written again
        pass
