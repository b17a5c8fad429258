"""extract: crash + resume, cooperating workers, Dask, fingerprints, bad input, dry-run sizes."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _extract_fixtures import array_digests, make_dataset

from pvi_pipeline.cache import CacheStore, store_status
from pvi_pipeline.cache.extraction import ExtractJob, Extractor, make_plan, prepare_store, run_local
from pvi_pipeline.errors import UserError
from pvi_pipeline.stages.extract import run


def _job(ds, out, **kw) -> ExtractJob:
    base = dict(
        datasets=[str(d) for d in ds],
        out=str(out),
        encoders=["vjepa2-tiny"],
        vlm=None,
        frames=2,
        anchor_stride=2,
        batch_size=8,
        # units of 4-5 samples in 2-3 shard files each: the kill, resume and concurrent-worker
        # tests below run on a sharded layout whose shards fill across encoder batches
        shard_samples=2,
    )
    return ExtractJob(**(base | kw))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds") / "ds", episodes=3, length=8)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, dataset):
    """An uninterrupted run (all its arrays hashed)."""
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    text, failed = run(_job([dataset], out), progress=False)
    assert failed == 0
    return out, array_digests(out)


def test_store_contents_and_rerun_is_noop(reference, dataset):
    out, digests = reference
    store = CacheStore.open(out)
    assert store.manifest().num_rows == sum(len(range(0, n, 2)) for n in (8, 9, 10))
    assert set(store.stats) == {"state", "action"} and set(store.stats["state"]) >= {
        "mean",
        "std",
        "min",
        "max",
        "q01",
        "q99",
    }
    assert store.layout.features["vjepa2"].large and not store.layout.features["state"].large
    t0 = time.perf_counter()
    text, failed = run(_job([dataset], out), progress=False)
    assert failed == 0 and "3 of 3 units already committed" in text
    assert time.perf_counter() - t0 < 5.0  # no model loaded, nothing decoded
    assert array_digests(out) == digests
    assert "3 done, 0 claimed, 0 failed, 0 pending" in store_status(out)


_KILL_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from pvi_pipeline.cache.extraction import ExtractJob
from pvi_pipeline.stages.extract import run
run(ExtractJob.model_validate_json(sys.argv[1]), progress=False)
"""


def test_relative_dataset_and_out_paths(tmp_path, dataset, reference, monkeypatch):
    """As quickstart calls it: paths relative to the working directory (the stats once joined a
    relative dataset root twice)."""
    shutil.copytree(dataset, tmp_path / "ds")
    monkeypatch.chdir(tmp_path)
    text, failed = run(_job([Path("ds")], Path("rel.zarr")), progress=False)
    assert failed == 0, text
    ours = array_digests(tmp_path / "rel.zarr")
    theirs = dict(reference[1])
    ours.pop("zarr.json"), theirs.pop("zarr.json")  # the root attributes name the dataset's folder
    assert ours == theirs
    assert CacheStore.open(tmp_path / "rel.zarr").fingerprint == CacheStore.open(reference[0]).fingerprint


def test_sigkill_then_rerun_is_byte_identical(tmp_path, dataset, reference):
    out = tmp_path / "killed.zarr"
    job = _job([dataset], out)
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, job.model_dump_json()])
    done_dir = out / "_ledger" / "done"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if done_dir.exists() and any(done_dir.glob("*.json")):
            break
        time.sleep(0.01)
    assert proc.poll() is None, "extract finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    store = CacheStore.open(out)
    committed = [u.id for u in store.units() if store.is_committed(u.id)]
    assert 1 <= len(committed) < 3
    text, failed = run(job, progress=False)
    assert failed == 0
    assert array_digests(out) == reference[1]
    litter = [p for p in out.rglob("*") if p.name.startswith(".tmp-") or p.name.endswith(".partial")]
    assert litter == []


def test_two_concurrent_workers_split_the_units(tmp_path, dataset, reference):
    out = tmp_path / "pair.zarr"
    job = _job([dataset], out)
    store = prepare_store(job, make_plan(job))
    extractors = [Extractor(job, store) for _ in range(2)]
    results: list = [None, None]

    def work(i):
        results[i] = run_local(job, CacheStore.open(out), progress=False, extractor=extractors[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    done = [[r.unit for r in rs if r.status == "done"] for rs in results]
    assert sorted(done[0] + done[1]) == sorted(u.id for u in store.units())  # none lost, none twice
    store.rebuild_manifest()
    assert array_digests(out) == reference[1]


def test_two_worker_processes_equal_one_worker(tmp_path, dataset, reference):
    from pvi_pipeline.cache.extraction import run_workers

    out = tmp_path / "procs.zarr"
    job = _job([dataset], out)
    store = prepare_store(job, make_plan(job))
    results = run_workers(job, store, 2, progress=False)
    done = [r.unit for r in results if r.status == "done"]
    assert sorted(done) == sorted(u.id for u in store.units())  # each unit once, none lost
    markers = store.ledger.done()
    assert all(m["worker"]["pid"] != os.getpid() for m in markers.values())  # in the workers
    store.rebuild_manifest()
    assert array_digests(out) == reference[1]  # byte for byte the 1-worker store
    assert store.manifest().equals(CacheStore.open(reference[0]).manifest())
    assert list(out.rglob(".tmp-*")) == [] and store.ledger.claimed() == {}


def test_dask_local_cluster_equals_local_run(tmp_path, dataset, reference):
    from distributed import Client, LocalCluster

    out = tmp_path / "dask.zarr"
    with (
        LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        text, failed = run(_job([dataset], out), scheduler=client, progress=False)
    assert failed == 0
    assert array_digests(out) == reference[1]


def test_the_same_dataset_at_another_path_continues_the_store(tmp_path, dataset):
    """Shared storage mounted at another path on a second machine: the fingerprint is the data's
    content identity, not its path, so extract there continues the same store."""
    import shutil

    out = tmp_path / "shared.zarr"
    moved = tmp_path / "other_mount" / "ds"
    shutil.copytree(dataset, moved)
    prepare_store(_job([dataset], out), make_plan(_job([dataset], out)))
    text, failed = run(_job([moved], out), progress=False)
    store = CacheStore.open(out)
    assert failed == 0 and all(store.is_committed(u.id) for u in store.units())
    assert make_plan(_job([moved], out)).layout.fingerprint() == store.fingerprint


def test_fingerprint_mismatch_is_refused(tmp_path, dataset, reference):
    out, _ = reference
    # the refusal names what differs, and does not offer the destructive flag first
    with pytest.raises(
        UserError, match=r"other settings.*window\.num_frames: store 2 vs now 3.*another --out"
    ) as err:
        run(_job([dataset], out, frames=3), progress=False)
    assert str(err.value).index("another --out") < str(err.value).index("--overwrite")
    copy = tmp_path / "over.zarr"
    run(_job([dataset], copy, anchor_stride=4), progress=False)
    text, failed = run(_job([dataset], copy), overwrite=True, progress=False)
    assert failed == 0 and array_digests(copy) == reference[1]


def test_corrupt_episode_fails_alone(tmp_path):
    from typer import Typer
    from typer.testing import CliRunner

    from pvi_pipeline.stages.extract import command

    # One file per episode, so that damaging a file damages one episode only.
    ds = make_dataset(tmp_path / "ds", episodes=3, length=8, seed=5, packed=False)
    video = sorted((ds / "videos").rglob("*.mp4"))
    bad = [v for v in video if "file-001" in v.name][0]  # episode 1, one camera
    bad.write_bytes(bad.read_bytes()[:200])
    out = tmp_path / "bad.zarr"
    app = Typer()
    app.command()(command)
    args = ["--dataset", str(ds), "--out", str(out), "--vlm", "none", "--frames", "2", "--anchor-stride", "4"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output
    assert "1 failed" in res.output and "episode 1" in res.output and bad.name in res.output
    store = CacheStore.open(out)
    assert [u.id for u in store.units() if store.is_committed(u.id)] == ["00_000000", "00_000002"]
    assert set(store.manifest().column("episode_index").to_pylist()) == {0, 2}
    assert "1 failed" in store_status(out)
    before = array_digests(out)
    res = CliRunner().invoke(app, args)  # still broken: fails again, committed units untouched
    assert res.exit_code == 1 and array_digests(out) == before


def test_stale_lease_is_taken_over(tmp_path, dataset, reference):
    out = tmp_path / "stale.zarr"
    job = _job([dataset], out, lease_timeout_s=1.0)
    store = prepare_store(job, make_plan(job))
    dead = store.ledger.claim("00_000001")  # a worker that claimed and died
    assert dead is not None and store.ledger.claim("00_000001") is None
    old = time.time() - 10
    os.utime(dead.path, (old, old))
    results = run_local(job, store, progress=False)
    assert {r.unit: r.status for r in results}["00_000001"] == "done"
    assert not dead.is_current()
    store.rebuild_manifest()
    assert array_digests(out) == reference[1]


def test_several_datasets_get_unique_units_and_keep_tasks(tmp_path, dataset):
    other = make_dataset(tmp_path / "ds2", episodes=2, length=8, seed=3, task="task b")
    job = _job([dataset, other], tmp_path / "multi.zarr", anchor_stride=8)
    plan = make_plan(job)
    ids = [u.id for u in plan.units]
    assert len(ids) == len(set(ids)) == 5
    assert [d.tasks for d in plan.layout.datasets] == [{0: "task a"}, {0: "task b"}]


def test_dry_run_shows_paper_sizes(dataset):
    job = _job(
        [dataset],
        "/nonexistent/never.zarr",
        encoders=["vjepa2-vitg-384"],
        vlm=None,
        frames=8,
        anchor_stride=1,
        device="cuda",
    )
    text, failed = run(job, dry_run=True)
    assert "19.5 MB" in text and "bfloat16" in text and "[6912, 1408]" in text
    assert not Path("/nonexistent/never.zarr").exists()


def test_store_records_the_loaded_encoders_identities(reference, dataset):
    from pvi_pipeline.encoders import load_encoder, load_vlm

    store = CacheStore.open(reference[0])
    recorded = store.encoders["vjepa2"]["identity"]
    assert len(recorded) == 64 and recorded == load_encoder("vjepa2-tiny").spec.identity
    with_vlm = make_plan(
        _job([dataset], "/nonexistent/x.zarr", encoders=["vjepa2-tiny", "dinov2-tiny"], vlm="vlm-tiny")
    )
    assert with_vlm.unidentified == []
    assert with_vlm.layout.encoders["dinov2"]["identity"] == load_encoder("dinov2-tiny").spec.identity
    vlm_identity = with_vlm.layout.vlm["identity"]
    assert len(vlm_identity) == 64 and vlm_identity == load_vlm("vlm-tiny").spec.identity


def _edit_one_tensor(folder: Path) -> None:
    from safetensors.torch import load_file, save_file

    weights = folder / "model.safetensors"
    tensors = load_file(weights)
    key = sorted(tensors)[0]
    tensors[key] = tensors[key].clone()
    tensors[key].view(-1)[0] += 1.0
    save_file(tensors, weights, metadata={"format": "pt"})


def test_other_weights_get_another_fingerprint_and_are_refused(tmp_path, dataset):
    import shutil

    from pvi_pipeline.encoders.presets import tiny_preset_dir

    original, edited = tmp_path / "original", tmp_path / "edited"
    shutil.copytree(tiny_preset_dir("vjepa2-tiny"), original)
    shutil.copytree(original, edited)
    _edit_one_tensor(edited)
    out = tmp_path / "w.zarr"
    job_a, job_b = (
        _job([dataset], out, encoders=[str(original)]),
        _job([dataset], out, encoders=[str(edited)]),
    )
    plan_a, plan_b = make_plan(job_a), make_plan(job_b)
    assert plan_a.layout.fingerprint() != plan_b.layout.fingerprint()  # only the weights differ
    store = prepare_store(job_a, plan_a)
    with pytest.raises(UserError, match="other settings"):
        run(job_b, progress=False)
    assert CacheStore.open(out).fingerprint == store.fingerprint
    replaced = prepare_store(job_b, plan_b, overwrite=True)
    assert replaced.fingerprint == plan_b.layout.fingerprint()


def test_worker_refuses_weights_that_changed_after_planning(tmp_path, dataset):
    import shutil

    from pvi_pipeline.encoders.presets import tiny_preset_dir

    folder = tmp_path / "enc"
    shutil.copytree(tiny_preset_dir("vjepa2-tiny"), folder)
    job = _job([dataset], tmp_path / "c.zarr", encoders=[str(folder)])
    store = prepare_store(job, make_plan(job))
    _edit_one_tensor(folder)  # e.g. another machine's copy of the checkpoint
    with pytest.raises(UserError, match="encoder vjepa2 loaded from .* planned with"):
        Extractor(job, store)


def test_missing_weights_refused_for_a_real_run(tmp_path, dataset, monkeypatch):
    monkeypatch.delenv("PVI_CHECKPOINT_DIR", raising=False)
    job = _job([dataset], tmp_path / "real.zarr", encoders=["vjepa2-vitg-384"])
    plan = make_plan(job)  # a dry run still gets its sizes
    assert (
        plan.layout.encoders["vjepa2"]["identity"] == "" and "vjepa2-vitg-fpc64-384" in plan.unidentified[0]
    )
    with pytest.raises(UserError, match="weights must be found.*no checkpoint folder"):
        run(job, progress=False)
    assert not (tmp_path / "real.zarr").exists()
    with pytest.raises(UserError, match="no checkpoint folder"):
        make_plan(job, identities=True)


def test_waiting_for_every_write_gives_the_same_store(tmp_path, dataset, reference, monkeypatch):
    """With no room for blocks queued behind the I/O thread, each write is waited for at once:
    the encoder thread stalls, but the store must be the same bytes."""
    from pvi_pipeline.cache import extraction

    monkeypatch.setattr(extraction, "MAX_PENDING_WRITE_BYTES", 0)
    out = tmp_path / "sync.zarr"
    text, failed = run(_job([dataset], out), progress=False)
    assert failed == 0 and array_digests(out) == reference[1]


# ---- one bad episode fails alone --------------------------------------------------------------


def _rewrite_episode_rows(ds: Path, episode: int, edit) -> Path:
    """Apply `edit(table) -> table` to the parquet rows of one episode (one file per episode)."""
    import pyarrow.parquet as pq

    (path,) = [
        p
        for p in sorted((ds / "data").rglob("*.parquet"))
        if episode in set(pq.read_table(p, columns=["episode_index"]).column(0).to_pylist())
    ]
    pq.write_table(edit(pq.read_table(path)), path)
    # an edit by another tool: the writer's checksum manifest no longer applies (the user guide's
    # way to accept a deliberate edit), so the checks below see the defect itself
    (ds / "meta" / "pvi_checksums.json").unlink(missing_ok=True)
    return path


def _state_13(t):
    import pyarrow as pa

    i = t.schema.get_field_index("observation.state")
    rows = [r[:13] for r in t.column(i).to_pylist()]
    return t.set_column(i, "observation.state", pa.array(rows, type=pa.list_(pa.float32(), 13)))


def _task_index_7(t):
    import pyarrow as pa

    i = t.schema.get_field_index("task_index")
    return t.set_column(i, "task_index", pa.array([7] * t.num_rows, type=pa.int64()))


BAD_EPISODES = {
    "state of 13 dims": (_state_13, "observation.state", "not all of length 14"),
    "no state column": (
        lambda t: t.drop_columns(["observation.state"]),
        "observation.state",
        "column missing",
    ),
    "empty episode": (lambda t: t.slice(0, 0), "episode_index", "no rows"),
    "task_index out of range": (_task_index_7, "task_index", "7 is not in the dataset's task table"),
}


@pytest.mark.parametrize("case", list(BAD_EPISODES))
def test_one_bad_episode_fails_alone(tmp_path, case, capsys):
    """Each defect that used to crash the statistics (or pass unnoticed) now fails only its own
    unit, naming file, episode and field; the other episodes are committed and the statistics
    come from them alone."""
    import numpy as np

    from pvi_pipeline.data.lerobot import load_episode
    from pvi_pipeline.data.stats import compute_stats

    edit, field, reason = BAD_EPISODES[case]
    ds = make_dataset(tmp_path / "ds", episodes=3, length=8, packed=False)  # a file per episode to damage
    bad_file = _rewrite_episode_rows(ds, 1, edit)
    out = tmp_path / "c.zarr"
    text, failed = run(_job([ds], out), progress=False)
    assert failed == 1
    store = CacheStore.open(out)
    (why,) = [f["reason"] for f in store.ledger.failed().values()]
    assert str(bad_file) in why and "episode 1" in why and repr(field) in why and reason in why
    assert why in text  # the summary says which unit failed and why
    assert sorted(u.id for u in store.units() if store.is_committed(u.id)) == ["00_000000", "00_000002"]
    good = np.concatenate([load_episode(ds, e).state for e in (0, 2)])
    assert np.allclose(store.stats["state"]["mean"], compute_stats(good)["mean"])
    if case == "empty episode":  # train's check of an incomplete cache says what is missing
        from pvi_pipeline.training.session import _warn_incomplete

        _warn_incomplete(store)
        warning = capsys.readouterr().err
        assert "1 of 3 episodes are not in the cache (1 failed extraction" in warning and why in warning


def test_an_unknown_codebase_version_is_refused(tmp_path):
    import json

    ds = make_dataset(tmp_path / "ds", episodes=1, length=8)
    info = json.loads((ds / "meta" / "info.json").read_text())
    (ds / "meta" / "info.json").write_text(json.dumps(info | {"codebase_version": "v3.7-bogus"}))
    with pytest.raises(
        UserError, match=r"info\.json: field 'codebase_version': unsupported version 'v3\.7-bogus'"
    ):
        run(_job([ds], tmp_path / "c.zarr"), progress=False)
    assert not (tmp_path / "c.zarr").exists()


# ---- worker processes: one dying fails only its unit, all die with their parent ---------------

_WORKERS_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from pvi_pipeline.cache.extraction import ExtractJob
from pvi_pipeline.stages.extract import run
text, failed = run(ExtractJob.model_validate_json(sys.argv[1]), workers=2, progress=False)
print(text)
sys.exit(1 if failed else 0)
"""


def _pool_workers(parent: int) -> list[int]:
    """Pids of the spawned pool workers of `parent` (not its resource tracker)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if int(fields[1]) == parent and b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            pids.append(int(stat.parent.name))
    return pids


def _start_two_workers(tmp_path, episodes: int = 6):
    ds = make_dataset(tmp_path / "ds", episodes=episodes, length=24)
    out = tmp_path / "w.zarr"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WORKERS_SCRIPT, _job([ds], out).model_dump_json()],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        if len(_pool_workers(proc.pid)) == 2 and any((out / "_ledger" / "leases").glob("*/g*.json")):
            return proc, out
        time.sleep(0.02)
    raise AssertionError(f"the workers never started: {proc.communicate()}")


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds worker pids in /proc")
def test_a_killed_worker_fails_nothing_but_its_attempt(tmp_path):
    """SIGKILL of one pool worker used to end the whole run (BrokenProcessPool); now the pool is
    rebuilt, the interrupted unit is extracted again, and the run completes."""
    proc, out = _start_two_workers(tmp_path)
    os.kill(_pool_workers(proc.pid)[0], signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout + stderr[-2000:]
    store = CacheStore.open(out)
    assert all(store.is_committed(u.id) for u in store.units()) and store.ledger.failed() == {}


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds worker pids in /proc")
def test_workers_die_with_their_parent(tmp_path):
    proc, out = _start_two_workers(tmp_path)
    workers = _pool_workers(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.time() + 15
    while time.time() < deadline and any(Path(f"/proc/{p}").exists() for p in workers):
        time.sleep(0.1)
    alive = []
    for p in workers:  # a zombie (state Z) has exited: only its parent could reap it
        try:
            if (Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z":
                alive.append(p)
        except OSError:
            pass
    assert alive == [], f"workers {alive} outlived the killed extract"
    text, failed = run(_job([tmp_path / "ds"], out), progress=False)  # and the store resumes
    assert failed == 0


def test_extract_stats_leave_out_an_episode_whose_file_changed(tmp_path):
    """A finite but changed row must not reach the normalization statistics: the stats skip the
    episodes whose files no longer match the writer's manifest (their units fail by name)."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pvi_pipeline.cache.extraction import dataset_stats
    from pvi_pipeline.data.lerobot import load_episode, open_dataset

    ds = make_dataset(tmp_path / "ds", episodes=3, length=8, packed=False)
    clean = dataset_stats([open_dataset(ds)])
    (path,) = [
        p
        for p in sorted((ds / "data").rglob("*.parquet"))
        if 1 in set(pq.read_table(p, columns=["episode_index"]).column(0).to_pylist())
    ]
    table = pq.read_table(path)
    i = table.schema.get_field_index("observation.state")
    rows = [[v + 100.0 for v in r] for r in table.column(i).to_pylist()]  # finite, and wrong
    pq.write_table(
        table.set_column(i, table.schema.field(i), pa.array(rows, type=table.schema.field(i).type)), path
    )
    stats = dataset_stats([open_dataset(ds)])
    good = np.concatenate([load_episode(ds, e).state for e in (0, 2)])
    assert np.allclose(stats["state"]["mean"], good.mean(axis=0), atol=1e-5)
    assert not np.allclose(stats["state"]["mean"], clean["state"]["mean"])  # episode 1 is left out
