"""The writer's packed v3.0 layout: many episodes per data/video file, size-bounded rollover,
exact read-back, and crash recovery (kill between the file renames and the commit record)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from pvi_pipeline.data import lerobot_writer, video
from pvi_pipeline.data.lerobot import DatasetError, LeRobotWriter, iter_episodes, open_dataset
from pvi_pipeline.data.stats import aggregate_stats, column_stats, compute_stats, image_stats
from pvi_pipeline.data.synthetic import random_episode, smooth_frames
from pvi_pipeline.data.video import VideoError, VideoSpec, concat_videos, read_video, write_video

VIEWS = ["cam_high", "cam_left_wrist"]
SIZE = (32, 48)
FPS = 50
ENV = ["box.x", "box.y"]
LENGTHS = (12, 15, 9, 14, 11, 13, 10)
TASKS = ("pick", "place", "pick", "stack", "place", "pick", "stack")
# Small bounds so that 7 tiny episodes span several files (an episode is ~4 kB of parquet and
# ~2.4 kB of mp4 per camera here); data and video roll over at different episodes.
LAYOUT = {"data_files_size_in_mb": 16_000 / 2**20, "video_files_size_in_mb": 6_000 / 2**20}


def _episodes():
    out = []
    for e, (n, task) in enumerate(zip(LENGTHS, TASKS, strict=True)):
        frames, state, action = random_episode(n, VIEWS, SIZE, seed=e)
        env = np.random.default_rng(100 + e).normal(size=(n, len(ENV))).astype(np.float32)
        out.append({"frames": frames, "state": state, "action": action, "env_state": env, "task": task})
    return out


EPISODES = _episodes()


def _writer(root, **kw):
    return LeRobotWriter(root, fps=FPS, views=VIEWS, image_size=SIZE, env_state_names=ENV, **(LAYOUT | kw))


def _add(w, e):
    ep = EPISODES[e]
    return w.add_episode(
        ep["frames"], ep["state"], ep["action"], task=ep["task"], seed=e, env_state=ep["env_state"]
    )


def _write(root, **kw):
    with _writer(root, **kw) as w:
        for e in range(len(EPISODES)):
            _add(w, e)
    return root


def _tree(root: Path) -> dict[str, bytes]:
    """Every file of the dataset, by relative path (the lock file must be gone)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    root = _write(tmp_path_factory.mktemp("packed") / "ref")
    return root, _tree(root)


def _episode_rows(root):
    return pq.read_table(next((root / "meta/episodes").glob("*/*.parquet"))).to_pylist()


def test_packed_layout_spans_several_files(reference):
    root, _ = reference
    eps = _episode_rows(root)
    data_files = [(e["data/chunk_index"], e["data/file_index"]) for e in eps]
    assert len(set(data_files)) > 1 and len(set(data_files)) < len(eps)  # several files, shared
    assert data_files == sorted(data_files)  # episodes fill files in order
    key = "observation.images.cam_high"
    video_files = [(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in eps]
    assert 1 < len(set(video_files)) < len(eps)
    assert video_files != data_files  # streams roll over independently
    assert sorted(p.relative_to(root).as_posix() for p in root.glob("data/*/*")) == [
        f"data/chunk-000/file-{i:03d}.parquet" for i in range(len(set(data_files)))
    ]
    # row ranges: contiguous global index, every data file holds exactly its episodes' rows
    starts = np.cumsum((0, *LENGTHS))
    assert [e["dataset_from_index"] for e in eps] == starts[:-1].tolist()
    assert [e["dataset_to_index"] for e in eps] == starts[1:].tolist()
    index = []
    for c, f in sorted(set(data_files)):
        rows = pq.read_table(root / f"data/chunk-{c:03d}/file-{f:03d}.parquet")
        mine = [e for e in eps if (e["data/chunk_index"], e["data/file_index"]) == (c, f)]
        assert rows.column("episode_index").to_pylist() == sum(
            ([e["episode_index"]] * e["length"] for e in mine), []
        )
        index += rows.column("index").to_pylist()
    assert index == list(range(sum(LENGTHS)))
    # video time ranges: per camera, each episode starts where the previous one of its file ended
    for view in VIEWS:
        k = f"observation.images.{view}"
        frames_before: dict[tuple, int] = {}
        for e in eps:
            where = (e[f"videos/{k}/chunk_index"], e[f"videos/{k}/file_index"])
            first = frames_before.get(where, 0)
            assert e[f"videos/{k}/from_timestamp"] == first / FPS
            assert e[f"videos/{k}/to_timestamp"] == (first + e["length"]) / FPS
            frames_before[where] = first + e["length"]
        for (c, f), n in frames_before.items():
            assert video.probe_video(root / f"videos/{k}/chunk-{c:03d}/file-{f:03d}.mp4")["frames"] == n
    info = json.loads((root / "meta/info.json").read_text())
    assert info["data_files_size_in_mb"] == LAYOUT["data_files_size_in_mb"]
    assert info["video_files_size_in_mb"] == LAYOUT["video_files_size_in_mb"]
    assert info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["total_episodes"] == len(LENGTHS) and info["total_frames"] == sum(LENGTHS)


def test_packed_dataset_reads_back_exactly(reference, tmp_path):
    root, _ = reference
    info = open_dataset(root)
    assert info.episodes == list(range(len(EPISODES))) and info.num_frames == sum(LENGTHS)
    assert info.tasks == {0: "pick", 1: "place", 2: "stack"}
    assert info.seeds == {e: e for e in range(len(EPISODES))}
    for e, (ep, want) in enumerate(zip(iter_episodes(info), EPISODES, strict=True)):
        np.testing.assert_array_equal(ep.state, want["state"])
        np.testing.assert_array_equal(ep.action, want["action"])
        np.testing.assert_array_equal(ep.env_state, want["env_state"])
        np.testing.assert_array_equal(ep.timestamp, (np.arange(len(ep)) / FPS).astype(np.float32))
        assert ep.task == want["task"]
        for view in VIEWS:
            # stream copy: the frames decode bit-identically to the episode encoded on its own
            alone = read_video(write_video(tmp_path / f"{e}_{view}.mp4", want["frames"][view], FPS)).frames
            np.testing.assert_array_equal(ep.frames[view], alone)


def test_chunks_roll_over_after_chunks_size_files(tmp_path):
    root = _write(tmp_path / "ds", chunks_size=2)
    key = "observation.images.cam_left_wrist"  # the stream with the most files (5)
    eps = _episode_rows(root)
    files = sorted({(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in eps})
    assert files == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]
    assert sorted(
        p.relative_to(root / "videos" / key).as_posix() for p in (root / "videos" / key).rglob("*.mp4")
    ) == [f"chunk-{c:03d}/file-{f:03d}.mp4" for c, f in files]
    assert json.loads((root / "meta/info.json").read_text())["chunks_size"] == 2
    for e, ep in enumerate(iter_episodes(root)):
        np.testing.assert_array_equal(ep.state, EPISODES[e]["state"])
        assert len(ep.frames["cam_left_wrist"]) == len(ep)


def test_per_episode_and_index_stats(reference):
    root, _ = reference
    eps = _episode_rows(root)
    table = pq.read_table(next((root / "meta/episodes").glob("*/*.parquet")))
    stats = json.loads((root / "meta/stats.json").read_text())
    start = 0
    parts = []
    for e, want in enumerate(EPISODES):
        n = len(want["state"])
        fi = np.arange(n)
        ref = {
            "observation.state": compute_stats(want["state"]),
            "observation.environment_state": compute_stats(want["env_state"]),
            "action": compute_stats(want["action"]),
            "timestamp": column_stats((fi / FPS).astype(np.float32)),
            "frame_index": column_stats(fi),
            "episode_index": column_stats(np.full(n, e)),
            "index": column_stats(start + fi),
            "task_index": column_stats(np.full(n, ["pick", "place", "stack"].index(want["task"]))),
        } | {f"observation.images.{v}": image_stats(want["frames"][v]) for v in VIEWS}
        for feat, st in ref.items():
            for name, value in st.items():
                assert table.column(f"stats/{feat}/{name}")[e].as_py() == value, (e, feat, name)
        assert eps[e]["stats/index/min"] == [float(start)] and eps[e]["stats/index/count"] == [n]
        parts.append(ref)
        start += n
    assert set(stats) == set(parts[0])
    for feat in parts[0]:
        assert stats[feat] == aggregate_stats([p[feat] for p in parts]), feat


# ---------------------------------------------------------------------------- crash recovery


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs in the writer."""


def _crash_then_resume(root, monkeypatch, at_episode, where):
    """Write episodes until `at_episode` dies at `where`, as a killed process would (no rollback,
    no finalize, the lock's flock released by the process exit), then reopen and finish."""
    w = _writer(root)
    monkeypatch.setattr(w, "_recover", lambda: None)  # a killed process runs no cleanup
    real_stats, real_data = lerobot_writer.image_stats, LeRobotWriter._write_data_file

    def stats(frames):  # runs right after each camera's file is renamed into place
        if w.num_episodes == at_episode and where == "between cameras":
            raise Killed
        return real_stats(frames)

    def data(self, *a, **kw):
        real_data(self, *a, **kw)
        if self.num_episodes == at_episode and where == "before commit":
            raise Killed

    monkeypatch.setattr(lerobot_writer, "image_stats", stats)
    monkeypatch.setattr(LeRobotWriter, "_write_data_file", data)
    for e in range(at_episode):
        _add(w, e)
    with pytest.raises(Killed):
        _add(w, at_episode)
    w._lock.close()  # the process is gone, its flock with it (the lock file stays behind)
    (root / "data/chunk-000/.file-000.parquet.999-deadbeef.tmp").write_bytes(b"half a file")
    monkeypatch.setattr(lerobot_writer, "image_stats", real_stats)
    monkeypatch.setattr(LeRobotWriter, "_write_data_file", real_data)
    return w


@pytest.mark.parametrize(
    "at_episode,where",
    [(1, "before commit"), (2, "between cameras"), (3, "before commit"), (6, "before commit")],
)
def test_resume_after_kill_equals_uninterrupted(reference, tmp_path, monkeypatch, at_episode, where):
    ref_root, ref_tree = reference
    root = tmp_path / "ds"
    _crash_then_resume(root, monkeypatch, at_episode, where)
    # the killed episode reached disk: some file holds rows or frames no commit record lists
    committed = sum(LENGTHS[:at_episode])
    on_disk = sum(pq.read_metadata(p).num_rows for p in root.glob("data/*/*.parquet"))
    if where == "before commit":
        assert on_disk == committed + LENGTHS[at_episode]
    high = root / "videos/observation.images.cam_high"
    assert sum(video.probe_video(p)["frames"] for p in high.rglob("*.mp4")) == committed + LENGTHS[at_episode]
    with _writer(root) as w:
        assert w.num_episodes == at_episode
        assert sum(pq.read_metadata(p).num_rows for p in root.glob("data/*/*.parquet")) == committed
        for e in range(w.num_episodes, len(EPISODES)):
            _add(w, e)
    assert _tree(root) == ref_tree  # byte for byte: no duplicate, nothing lost, same packing


def test_killed_process_is_recovered_on_reopen(reference, tmp_path):
    """A real kill: the child process exits hard right before episode 4's commit record."""
    ref_root, ref_tree = reference
    root = tmp_path / "ds"
    script = f"""
import os, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
import test_data_packed as t
from pvi_pipeline.data import lerobot_writer
real = lerobot_writer.write_json_atomic
def commit(path, obj, **kw):
    if str(path).endswith("episode_000004.json"):
        os._exit(9)
    return real(path, obj, **kw)
lerobot_writer.write_json_atomic = commit
w = t._writer({str(root)!r})
for e in range(len(t.EPISODES)):
    t._add(w, e)
"""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 9, proc.stderr
    assert len(list((root / "meta/pvi_commits").glob("*.json"))) == 4
    with _writer(root) as w:
        assert w.num_episodes == 4
        for e in range(4, len(EPISODES)):
            _add(w, e)
    assert _tree(root) == ref_tree


def test_failed_and_rejected_episodes_leave_the_store_intact(reference, tmp_path, monkeypatch):
    ref_root, ref_tree = reference
    root = tmp_path / "ds"
    real_concat = lerobot_writer.concat_videos
    with _writer(root) as w:
        for e in range(3):
            _add(w, e)
        # rejected before anything is written: a camera with the wrong frame count
        ep = EPISODES[3]
        bad = {**ep["frames"], "cam_left_wrist": ep["frames"]["cam_left_wrist"][:-1]}
        with pytest.raises(DatasetError) as err:
            w.add_episode(bad, ep["state"], ep["action"], task=ep["task"], env_state=ep["env_state"])
        assert err.value.field == "observation.images.cam_left_wrist" and err.value.episode == 3
        # fails while being written (second camera): rolled back before the error propagates

        def second_camera_fails(path, sources, fps):
            if "cam_left_wrist" in str(path):
                raise VideoError(path, "disk full")
            return real_concat(path, sources, fps)

        monkeypatch.setattr(lerobot_writer, "concat_videos", second_camera_fails)
        with pytest.raises(VideoError, match="disk full"):
            _add(w, 3)
        monkeypatch.setattr(lerobot_writer, "concat_videos", real_concat)
        assert w.num_episodes == 3
        assert sum(pq.read_metadata(p).num_rows for p in root.glob("data/*/*.parquet")) == sum(LENGTHS[:3])
        for e in range(3, len(EPISODES)):
            _add(w, e)
    assert not (root / "meta/pvi_writer.lock").exists()
    assert _tree(root) == ref_tree


def test_lock_file_is_removed_on_close_and_on_refusal(reference, tmp_path):
    root = tmp_path / "ds"
    with _writer(root) as w:
        _add(w, 0)
        assert (root / "meta/pvi_writer.lock").exists()
    assert not (root / "meta/pvi_writer.lock").exists()
    with pytest.raises(Exception, match="resume"):
        _writer(root, resume=False)
    assert not (root / "meta/pvi_writer.lock").exists()
    with pytest.raises(Exception, match="different schema"):  # the layout is part of the schema
        _writer(root, video_files_size_in_mb=1.0)
    assert not (root / "meta/pvi_writer.lock").exists()


# ---------------------------------------------------------------------------- remux helper


@pytest.mark.parametrize("codec", ["libx264", "libsvtav1"])
def test_concat_videos_is_stream_copy_and_truncates_back(tmp_path, codec):
    spec = VideoSpec(codec=codec, crf=30 if codec == "libsvtav1" else 18)
    parts = [smooth_frames(n, 64, 96, seed=n) for n in (11, 8, 9)]
    files = [write_video(tmp_path / f"ep{e}.mp4", f, FPS, spec) for e, f in enumerate(parts)]
    alone = [read_video(f).frames for f in files]
    ab = tmp_path / "ab.mp4"
    assert concat_videos(ab, [(files[0], None), (files[1], None)], FPS) == [len(parts[0]), len(parts[1])]
    abc = tmp_path / "abc.mp4"
    concat_videos(abc, [(ab, None), (files[2], None)], FPS)
    full = read_video(abc)
    np.testing.assert_array_equal(full.frames, np.concatenate(alone))
    np.testing.assert_allclose(full.timestamps, np.arange(len(full.frames)) / FPS)
    n0, n1 = len(parts[0]), len(parts[1])
    mid = read_video(abc, n0 / FPS, (n0 + n1) / FPS)
    np.testing.assert_array_equal(mid.frames, alone[1])
    cut = tmp_path / "cut.mp4"
    concat_videos(cut, [(abc, n0 + n1)], FPS)  # keep the first two episodes
    assert cut.read_bytes() == ab.read_bytes()
    other = write_video(tmp_path / "other.mp4", parts[0][:, :32], FPS, spec)  # another size
    with pytest.raises(VideoError, match="stream copy"):
        concat_videos(tmp_path / "x.mp4", [(files[0], None), (other, None)], FPS)
    with pytest.raises(VideoError, match="fewer"):
        concat_videos(tmp_path / "y.mp4", [(files[0], n0 + 5)], FPS)
