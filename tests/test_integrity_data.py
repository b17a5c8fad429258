"""Issue #31, data side: nothing silently wrong in LeRobot datasets and `pvi-pipeline demos`.

- dataset identity covers content, and corrupt bytes are refused on read (item 3);
- a kill at any write of the writer's finalize is healed by the re-run (item 5);
- info.json's fps is checked against the timestamps and the video streams (item 6);
- `demos`: seeds that used to overflow, an --out that is a file or read-only, --help (item 12);
- a refused `demos` run changes nothing (item 16).
"""

import errno
import fcntl
import json
import os
import pathlib
import shutil
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pvi_pipeline import cli
from pvi_pipeline.data import lerobot_writer
from pvi_pipeline.data.lerobot import DatasetError, LeRobotWriter, load_episode, open_dataset
from pvi_pipeline.data.synthetic import random_episode
from pvi_pipeline.schemas.keys import VIEWS
from pvi_pipeline.stages import demos

SIZE = (32, 48)
LENGTHS = (12, 15, 10)
DATA_FILE = "data/chunk-000/file-000.parquet"
MANIFEST = "meta/pvi_checksums.json"  # the writer's sha256 of every file it wrote
TASK = "press_button"


def _write(root, lengths=LENGTHS, fps=50, **layout):
    """Write (or continue up to) one episode per length."""
    with LeRobotWriter(root, fps=fps, views=["cam_high", "cam_left_wrist"], image_size=SIZE, **layout) as w:
        for e, n in list(enumerate(lengths))[w.num_episodes :]:
            frames, state, action = random_episode(n, ["cam_high", "cam_left_wrist"], SIZE, seed=e)
            w.add_episode(frames, state, action, task="pick", seed=e)
    return root


def _age(root, seconds=3600):
    """Set the mtime of `root` (a file) or of every file under it `seconds` back: only hashes of
    files that have not changed for a while are reused (checksums.RACY_NS)."""
    then = time.time() - seconds
    for p in [root] if root.is_file() else root.rglob("*"):
        if p.is_file():
            os.utime(p, (then, then))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = _write(tmp_path_factory.mktemp("integrity") / "ds")
    _age(root)
    return root


def _copy(root, dest):
    """A copy with the mtimes kept (copy2), without the reader's hash cache of the original."""
    shutil.copytree(root, dest, ignore=shutil.ignore_patterns("pvi_hashes.json"))
    return dest


def _flip(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def _parquet_offsets(path) -> dict[str, int]:
    """One byte offset per position class of a parquet file: magic, page headers and page data of
    several column chunks (first and later row groups, vectors and index columns), footer
    (thrift metadata), footer length, trailing magic."""
    md = pq.read_metadata(path)
    size = path.stat().st_size
    footer_len = int.from_bytes(path.read_bytes()[-8:-4], "little")
    offsets = {"head magic": 0, "head magic end": 3}
    for rg in (0, md.num_row_groups - 1):
        for col in (0, 1, md.num_columns - 1):
            c = md.row_group(rg).column(col)
            start = c.dictionary_page_offset or c.data_page_offset
            name = f"rg{rg} {c.path_in_schema}"
            offsets[f"{name} page header"] = start + 2
            offsets[f"{name} page data"] = start + c.total_compressed_size // 2
            offsets[f"{name} last byte"] = start + c.total_compressed_size - 1
    footer = size - 8 - footer_len
    offsets |= {
        "footer start": footer,
        "footer middle": footer + footer_len // 2,
        "footer end": size - 9,
        "footer length": size - 8,
        "tail magic": size - 1,
    }
    return offsets


def _episodes_of(root, rel):
    info = open_dataset(root)
    return [e for e in info.episodes if info.locations[e].data_path == root / rel]


# ---------------------------------------------------------------------------- item 3


def test_every_byte_flip_in_a_data_parquet_changes_the_identity_and_is_refused_by_name(dataset, tmp_path):
    """A dataset of the project's writer: every flipped byte, wherever it lies in the parquet,
    changes the dataset identity (so `extract` does not reuse a cache of the old content), and
    loading any episode of the file is refused with an error naming the file, the episode and
    the field: nothing loads with changed values."""
    ident = open_dataset(dataset).identity
    episodes = _episodes_of(dataset, DATA_FILE)
    assert len(episodes) == len(LENGTHS)  # packed: the three episodes share the file
    for where, offset in _parquet_offsets(dataset / DATA_FILE).items():
        root = _copy(dataset, tmp_path / f"flip_{offset}")
        path = root / DATA_FILE
        _flip(path, offset)
        assert open_dataset(root).identity != ident, where
        for ep in episodes:
            with pytest.raises(DatasetError) as err:
                load_episode(root, ep)
            assert (err.value.file, err.value.episode, err.value.field) == (str(path), ep, "data"), where
            assert str(path) in str(err.value) and f"episode {ep}" in str(err.value), where
        shutil.rmtree(root)


def test_without_a_manifest_every_flip_changes_the_identity(dataset, tmp_path):
    """A dataset with no recorded checksums (written before they existed, or by LeRobot): every
    flip changes the identity (so a cache of the old content is not reused), and a flip inside
    a data page is refused on read by the page checksum."""
    base = _copy(dataset, tmp_path / "base")
    (base / MANIFEST).unlink(missing_ok=True)
    ident = open_dataset(base).identity
    for where, offset in _parquet_offsets(base / DATA_FILE).items():
        root = _copy(base, tmp_path / f"flip_{offset}")
        _flip(root / DATA_FILE, offset)
        try:
            changed = open_dataset(root).identity != ident
        except DatasetError as err:  # refused, by name
            changed = str(root / DATA_FILE) in str(err)
        assert changed, where
        if where.endswith("page data"):
            ep = int(where.split()[0].removeprefix("rg"))  # one row group per episode
            with pytest.raises(DatasetError, match="cannot read parquet") as err:
                load_episode(root, ep)
            assert err.value.file == str(root / DATA_FILE) and err.value.episode == ep
        shutil.rmtree(root)


def test_flipped_mp4_and_metadata_bytes_are_refused(dataset, tmp_path):
    video = "videos/observation.images.cam_left_wrist/chunk-000/file-000.mp4"
    root = _copy(dataset, tmp_path / "video")
    size = (root / video).stat().st_size
    _flip(root / video, size // 2)
    with pytest.raises(DatasetError) as err:
        load_episode(root, 1)
    assert err.value.file == str(root / video) and err.value.field == "observation.images.cam_left_wrist"

    root = _copy(dataset, tmp_path / "meta")
    episodes = next((root / "meta/episodes").glob("*/*.parquet"))
    _flip(episodes, episodes.stat().st_size // 2)
    with pytest.raises(DatasetError) as err:
        open_dataset(root)
    assert err.value.file == str(episodes)


def test_extract_plans_another_cache_for_a_flipped_byte(dataset, tmp_path):
    """The cache fingerprint holds the dataset identity: a dataset changed in place (same
    sizes) no longer matches a cache extracted from it before."""
    from pvi_pipeline.cache.extraction import ExtractJob, make_plan

    root = _copy(dataset, tmp_path / "ds")
    job = ExtractJob(datasets=[str(root)], out=str(tmp_path / "c.zarr"), vlm=None, frames=2)
    before = make_plan(job, identities=False).layout.fingerprint()
    _flip(root / "videos/observation.images.cam_high/chunk-000/file-000.mp4", 1000)
    assert make_plan(job, identities=False).layout.fingerprint() != before


def test_identity_reuses_the_hashes_of_unchanged_files(dataset, tmp_path, monkeypatch):
    from pvi_pipeline.data import checksums

    root = _copy(dataset, tmp_path / "ds")
    real = checksums.file_sha256
    hashed = []
    monkeypatch.setattr(checksums, "file_sha256", lambda p: hashed.append(p) or real(p))
    checksums._MEMO.clear()
    ident = open_dataset(root).identity
    data_files = {root / DATA_FILE, *root.glob("videos/*/*/*.mp4")}
    assert data_files <= set(hashed)
    assert (root / checksums.HASH_CACHE_FILE).is_file()

    hashed.clear()
    checksums._MEMO.clear()  # as a new process: only the cache file is left
    assert open_dataset(root).identity == ident
    assert not data_files & set(hashed)  # nothing big hashed again
    for ep in open_dataset(root).episodes:  # loads check the same files: no hashing either
        load_episode(root, ep)
    assert not data_files & set(hashed)

    # A changed file is hashed again (its mtime moved), the identity follows.
    _flip(root / DATA_FILE, 0)
    _flip(root / DATA_FILE, 0)  # flipped back: the content is the same again
    _age(root / DATA_FILE, seconds=60)
    hashed.clear()
    assert open_dataset(root).identity == ident and hashed == [root / DATA_FILE]


def test_a_hash_cache_that_cannot_be_written_is_no_error(dataset, tmp_path, monkeypatch):
    from pvi_pipeline.data import checksums

    root = _copy(dataset, tmp_path / "ds")

    def read_only(*a, **kw):
        raise OSError(errno.EROFS, "Read-only file system", str(root / checksums.HASH_CACHE_FILE))

    monkeypatch.setattr(checksums, "write_json_atomic", read_only)
    checksums._MEMO.clear()
    assert open_dataset(root).identity == open_dataset(dataset).identity
    assert not (root / checksums.HASH_CACHE_FILE).exists()
    load_episode(root, 2)


def test_datasets_without_recorded_checksums_still_read_and_continue(dataset, tmp_path):
    """As written before this change: no manifest, no sha256 in the commit records."""
    root = _copy(dataset, tmp_path / "old")
    (root / MANIFEST).unlink(missing_ok=True)
    for path in (root / "meta/pvi_commits").glob("*.json"):
        rec = json.loads(path.read_text())
        rec["data"].pop("sha256", None)
        for entry in rec["videos"].values():
            entry.pop("sha256", None)
        path.write_text(json.dumps(rec))
    info = open_dataset(root)
    assert info.identity
    want = [load_episode(dataset, e).state for e in info.episodes]
    for e in info.episodes:
        np.testing.assert_array_equal(load_episode(root, e).state, want[e])
    _write(root, lengths=(*LENGTHS, 9))  # continued by today's writer: the manifest is back
    info = open_dataset(root)
    assert json.loads((root / MANIFEST).read_text())["episodes"] == 4 and len(info.episodes) == 4
    for e in info.episodes:
        load_episode(root, e)
    assert info.identity


# ---------------------------------------------------------------------------- item 5


def _demos_cfg(out, episodes, **kw):
    return demos.DemosConfig(tasks=[TASK], episodes=episodes, out=str(out), seed=0, image_size=SIZE, **kw)


def _demos_writer(out):
    """The writer `demos` opens for TASK (its fps, cameras, environment_state)."""
    from pvi_pipeline.sim import SimEnv

    names = demos.env_state_names(_demos_cfg(out, 1))
    return LeRobotWriter(out, fps=int(SimEnv.fps), views=list(VIEWS), image_size=SIZE, env_state_names=names)


def _add_demo(writer, e):
    from pvi_pipeline.sim import get_task

    n = 10 + e
    frames, state, action = random_episode(n, VIEWS, SIZE, seed=e)
    env = np.random.default_rng(e).normal(size=(n, writer.schema.env_state_dim)).astype(np.float32)
    writer.add_episode(
        frames,
        state,
        action,
        task=get_task(TASK).instruction,
        seed=e,
        extra={"sim_task": TASK},
        env_state=env,
    )


def _fake_demos(out, episodes):
    """A dataset as `demos --task TASK --episodes N --seed 0 --image-size 32x48` leaves it (its
    episodes synthetic: no simulation needed)."""
    with _demos_writer(out) as w:
        for e in range(w.num_episodes, episodes):
            _add_demo(w, e)
    (out / demos.CONFIG_FILE).write_text(json.dumps(_demos_cfg(out, episodes).model_dump(), indent=2))
    return out


def _demos_args(out, episodes, *extra):
    size = "x".join(map(str, SIZE))
    return [
        "demos",
        "--task",
        TASK,
        "--episodes",
        str(episodes),
        "--out",
        str(out),
        "--image-size",
        size,
        *extra,
    ]


def _meta(root):
    """The metadata files finalize writes, by name (not the reader's hash cache)."""
    files = {
        p.name: p.read_bytes() for p in sorted((root / "meta").glob("*.*")) if p.name != "pvi_hashes.json"
    }
    files["episodes"] = next((root / "meta/episodes").glob("*/*.parquet")).read_bytes()
    return files


class Killed(BaseException):
    pass


def _kill_at_write(k, monkeypatch):
    """Every metadata write of the writer raises Killed from the k-th on (0: the first)."""
    calls = []

    def dying(real):
        def write(*a, **kw):
            calls.append(a[0])
            if len(calls) > k:
                raise Killed
            return real(*a, **kw)

        return write

    monkeypatch.setattr(lerobot_writer, "write_json_atomic", dying(lerobot_writer.write_json_atomic))
    monkeypatch.setattr(
        lerobot_writer.fmt, "write_parquet_atomic", dying(lerobot_writer.fmt.write_parquet_atomic)
    )


def _assert_refused_until_rerun(root, k):
    """Opening refuses the metadata, or (killed before any of it was written) it is the last
    finalize's and every episode's load refuses the files that have changed since."""
    try:
        info = open_dataset(root)
    except DatasetError as err:
        assert "re-run" in str(err), (k, str(err))
        return
    assert info.episodes == [0, 1], k
    for ep in info.episodes:
        with pytest.raises(DatasetError, match="re-run"):
            load_episode(info, ep)


def test_a_kill_at_each_write_of_finalize_is_healed_by_the_rerun(tmp_path, monkeypatch, capsys):
    reference = _fake_demos(tmp_path / "reference", 3)
    two = _fake_demos(tmp_path / "two", 2)
    with _demos_writer(tmp_path / "count") as w:
        _add_demo(w, 0)
        writes = []
        real = lerobot_writer.write_json_atomic, lerobot_writer.fmt.write_parquet_atomic
        monkeypatch.setattr(
            lerobot_writer, "write_json_atomic", lambda *a, **k: writes.append(1) or real[0](*a, **k)
        )
        monkeypatch.setattr(
            lerobot_writer.fmt, "write_parquet_atomic", lambda *a: writes.append(1) or real[1](*a)
        )
        w.finalize()
        monkeypatch.undo()
    assert len(writes) >= 5  # tasks, episodes, stats, seeds, info (and whatever else finalize writes)

    for k in range(len(writes) + 1):  # k = len(writes): killed after its last write
        out = _copy(two, tmp_path / f"killed_{k}")
        w = _demos_writer(out)
        _add_demo(w, 2)  # the third episode is committed, then finalize is killed at write k
        _kill_at_write(k, monkeypatch)
        if k < len(writes):
            with pytest.raises(Killed):
                w.close()
        else:
            w.close()
        monkeypatch.undo()
        if k < len(writes):  # a reader never takes the half-written metadata for a dataset
            _assert_refused_until_rerun(out, k)

        capsys.readouterr()
        assert cli.run(_demos_args(out, 3, "--seed", "0")) == 0, k
        assert f"{out}: 3 episodes, {10 + 11 + 12} frames" in capsys.readouterr().out, k
        info = json.loads((out / "meta/info.json").read_text())
        assert (info["total_episodes"], info["total_frames"]) == (3, 33), k
        stats = json.loads((out / "meta/stats.json").read_text())
        assert stats["observation.state"]["count"] == [33], k
        seeds = json.loads((out / "meta/pvi_seeds.json").read_text())["episodes"]
        assert [r["episode_index"] for r in seeds] == [0, 1, 2], k
        assert _meta(out) == _meta(reference), k  # as if never interrupted
        assert open_dataset(out).episodes == [0, 1, 2] and open_dataset(out).identity, k
        shutil.rmtree(out)


def test_a_rerun_removes_the_lock_a_writer_killed_after_its_last_write_left(tmp_path, capsys):
    """SIGKILL after finalize's last write, before the lock file is removed: the re-run has
    nothing to write, and still leaves the folder as an uninterrupted run does. A live
    writer's lock is never removed."""
    from pvi_pipeline.data.lerobot_writer import lock_path, remove_stale_lock

    out = _fake_demos(tmp_path / "d", 3)
    lock = lock_path(out)
    lock.write_text("")  # what the killed writer left
    assert cli.run(_demos_args(out, 3, "--seed", "0")) == 0
    assert not lock.exists()
    with open(lock, "w") as held:  # a live writer (this process) holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert not remove_stale_lock(out) and lock.exists()
    assert remove_stale_lock(out) and not lock.exists()


# ---------------------------------------------------------------------------- item 6


def _set_fps(root, fps):
    path = root / "meta/info.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"fps": fps}))


def _retime(root, fps):
    """Rewrite the data parquet's timestamps as frame_index / fps."""
    path = root / DATA_FILE
    table = pq.read_table(path)
    ts = (table.column("frame_index").to_numpy() / fps).astype(np.float32)
    pq.write_table(
        table.set_column(table.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)), path
    )


@pytest.mark.parametrize("data_fps,info_fps", [(50, 25), (20, 30)])
def test_info_fps_other_than_the_timestamps_is_refused(tmp_path, data_fps, info_fps):
    root = _write(tmp_path / "ds", lengths=(12, 9), fps=data_fps)
    _set_fps(root, info_fps)
    with pytest.raises(DatasetError) as err:
        open_dataset(root)
    assert err.value.file == str(root / DATA_FILE) and err.value.field == "timestamp"
    assert f"rows are {data_fps} fps" in str(err.value) and f"info.json says fps {info_fps}" in str(err.value)


def test_info_fps_other_than_the_video_streams_is_refused(tmp_path):
    root = _write(tmp_path / "ds", lengths=(12, 9), fps=20)
    _set_fps(root, 30)
    _retime(root, 30)  # the rows agree with info.json; the mp4s are still 20 fps
    with pytest.raises(DatasetError) as err:
        open_dataset(root)
    video = root / "videos/observation.images.cam_high/chunk-000/file-000.mp4"
    assert err.value.file == str(video) and err.value.field == "observation.images.cam_high"
    assert "video stream is 20 fps" in str(err.value) and "info.json says fps 30" in str(err.value)


def test_an_episode_at_another_rate_is_refused_when_loaded(tmp_path):
    root = _write(tmp_path / "ds", lengths=(12, 9), fps=50, packed=False)
    path = root / "data/chunk-000/file-001.parquet"
    table = pq.read_table(path)
    ts = (table.column("frame_index").to_numpy() / 25).astype(np.float32)
    pq.write_table(
        table.set_column(table.schema.get_field_index("timestamp"), "timestamp", pa.array(ts)), path
    )
    load_episode(root, 0)
    with pytest.raises(DatasetError, match="rows are 25 fps") as err:
        load_episode(root, 1)
    assert (err.value.file, err.value.episode) == (str(path), 1)


# ---------------------------------------------------------------------------- item 12


def test_demos_seed_past_the_old_overflow_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "ds"
    assert cli.run(_demos_args(out, 1, "--seed", "42950")) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "--seed 42950" in err and f"[0, {demos.MAX_SEED}]" in err
    assert not out.exists()


def test_the_largest_allowed_seed_gives_valid_seeds_below_eval_seeds():
    from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE
    from pvi_pipeline.sim.tasks import make_task

    cfg = _demos_cfg("unused", 1, max_attempts=demos.SEED_STRIDE)
    cfg.seed = demos.MAX_SEED
    demos._check_seeds(cfg)  # accepted
    last = cfg.seed * demos.SEED_STRIDE + cfg.attempts() - 1
    assert last < EVAL_SEED_BASE
    make_task(TASK).init_for_seed(last)  # the sim takes it
    cfg.seed += 1
    with pytest.raises(demos.UserError, match="--seed"):
        demos._check_seeds(cfg)


def test_demos_out_that_is_a_file_is_a_one_line_error(tmp_path, capsys):
    out = tmp_path / "a_file"
    out.write_text("not a folder")
    assert cli.run(_demos_args(out, 1)) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert f"--out {out}: is a file" in err
    assert out.read_text() == "not a folder"


def test_demos_read_only_out_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if os.geteuid() == 0:  # root writes anywhere: let the file system refuse as it would a user
        real_mkdir = pathlib.Path.mkdir

        def mkdir(self, *a, **kw):
            if ro in self.parents:
                raise PermissionError(errno.EACCES, "Permission denied", str(self))
            return real_mkdir(self, *a, **kw)

        monkeypatch.setattr(pathlib.Path, "mkdir", mkdir)
    try:
        assert cli.run(_demos_args(ro / "ds", 1)) == 2
    finally:
        ro.chmod(0o755)
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert f"--out {ro / 'ds'}" in err and "Permission denied" in err
    assert list(ro.iterdir()) == []


def test_demos_help_fits_100_columns(capsys):
    assert cli.run(["demos", "--help"]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= 100
    for flag in ("--task", "--episodes", "--out", "--seed", "--image-size", "--preview", "--max-attempts"):
        assert flag in text


# ---------------------------------------------------------------------------- item 16


def _snapshot(root):
    return {
        str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))
    }


def test_a_refused_demos_run_changes_nothing(tmp_path, capsys):
    out = _fake_demos(tmp_path / "ds", 2)
    before = _snapshot(out)
    refusals = {
        "other seed": (_demos_args(out, 2, "--seed", "5"), "seed"),
        "other image size": (
            ["demos", "--task", TASK, "--episodes", "2", "--out", str(out), "--image-size", "64x64"],
            "image_size",
        ),
        "other tasks": (
            [
                "demos",
                "--task",
                "transfer_cube",
                "--episodes",
                "2",
                "--out",
                str(out),
                "--image-size",
                "32x48",
            ],
            "tasks",
        ),
    }
    for name, (args, says) in refusals.items():
        assert cli.run(args) == 2, name
        assert says in capsys.readouterr().err, name
        assert _snapshot(out) == before, name

    # Another writer holds the dataset, and this run wants more episodes than it has.
    with open(out / "meta/pvi_writer.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        before = _snapshot(out)
        assert cli.run(_demos_args(out, 3, "--max-attempts", "7")) == 2
        assert "another LeRobotWriter" in capsys.readouterr().err
        assert _snapshot(out) == before
