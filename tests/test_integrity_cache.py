"""Issue #31, cache side: a damaged cache stops with an error that names it; extract's flags give
one-line errors; leases tell machines that share a hostname apart; preset folders are
team-readable; one name per encoder across commands."""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _extract_fixtures import make_dataset

from pvi_pipeline import cli
from pvi_pipeline.cache.loader import CacheLoader
from pvi_pipeline.cache.synthetic import make_synthetic_store
from pvi_pipeline.errors import USER_ERROR_EXIT_CODE, UserError

UNIT = "00_000001"  # episode 1: 8 samples in the stores below


def _store(tmp_path, **kw):
    kw.setdefault("shard_samples", 0)  # a chunk file per sample; shards: test_cache_shards.py
    return make_synthetic_store(tmp_path / "c.zarr", num_episodes=3, lengths=[6, 8, 7], **kw)


def _read_every_sample(path, **kw) -> None:
    loader = CacheLoader(path, batch_size=4, seed=0, num_workers=1, **kw)
    try:
        for _ in range(-(-loader.num_samples // 4) + 1):
            next(loader)
    finally:
        loader.close()


def _chunk(store, feature: str, row: int) -> Path:
    return next((store.path / feature / f"ep_{UNIT}").glob(f"c.{row}.*"))


def _named(err: pytest.ExceptionInfo, store, what: str, sample: int | None = 3) -> str:
    text = str(err.value)
    assert str(store.path) in text and f"unit {UNIT} (episode 1 of synthetic)" in text, text
    assert what in text and "\n" not in text, text
    if sample is not None:
        assert f"sample {sample}:" in text, text
    return text


# -- item 1: damaged chunk files ------------------------------------------------------------


@pytest.mark.parametrize("compress", [False, True])
def test_truncated_chunk_is_named(tmp_path, compress):
    store = _store(tmp_path, compress=compress)
    path = _chunk(store, "vjepa2", 3)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError) as err:
        _read_every_sample(store.path)
    text = _named(err, store, f"vjepa2/ep_{UNIT}/{path.name} is truncated")
    assert f"delete {store.path}/_ledger/done/{UNIT}.json" in text


@pytest.mark.parametrize("feature", ["vjepa2", "vl_embs"])
def test_deleted_chunk_is_named_not_read_as_fill(tmp_path, feature):
    store = _store(tmp_path)
    path = _chunk(store, feature, 3)
    path.unlink()
    with pytest.raises(UserError) as err:
        _read_every_sample(store.path)
    _named(err, store, f"{feature}/ep_{UNIT}/{path.name} is missing")


@pytest.mark.parametrize(("feature", "itemsize"), [("vjepa2", 2), ("vl_embs", 4)])
def test_flipped_exponent_bit_is_named(tmp_path, feature, itemsize):
    """One flipped bit in a value's exponent byte (bf16 features, then float32) turns it into
    1e38 or NaN: the loader stops on that sample instead of training on it. In a store made
    before chunk checksums, where only the value check sees it (crc32c: test_cache_checksums.py)."""
    store = _store(tmp_path, checksum="none")
    path = _chunk(store, feature, 3)
    data = bytearray(path.read_bytes())
    dtype = np.uint16 if itemsize == 2 else np.uint32
    bits = np.frombuffer(bytes(data), dtype=dtype)
    small = int(np.flatnonzero((bits >> (8 * itemsize - 8)) & 0x7F < 0x40)[0])  # |x| < 2
    data[small * itemsize + itemsize - 1] ^= 0x40  # the exponent's top bit
    path.write_bytes(bytes(data))
    with pytest.raises(UserError) as err:
        _read_every_sample(store.path)
    _named(err, store, "holds NaN, inf or values beyond")


def test_undecodable_compressed_chunk_is_named(tmp_path):
    store = _store(tmp_path, compress=True, checksum="none")  # crc32c would catch it first
    path = _chunk(store, "vjepa2", 3)
    data = bytearray(path.read_bytes())
    data[4] ^= 0xFF  # the uncompressed size in the blosc header
    path.write_bytes(bytes(data))
    with pytest.raises(UserError) as err:
        _read_every_sample(store.path)
    _named(err, store, "does not decode")


@pytest.mark.parametrize("damage", ["delete", "truncate"])
def test_damaged_small_feature_shard_is_named_at_start(tmp_path, damage):
    """state, action and the indices live in one shard file per unit, read when the loader
    starts: a deleted one would read as NaN / -1 fill values."""
    store = _store(tmp_path)
    path = next((store.path / "state" / f"ep_{UNIT}").glob("c.*"))
    if damage == "delete":
        path.unlink()
    else:
        path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(UserError) as err:
        CacheLoader(store.path, batch_size=4)
    _named(err, store, "is missing" if damage == "delete" else "fails its crc32c checksum", sample=None)


@pytest.mark.parametrize("checksum", ["crc32c", "none"])
def test_flipped_byte_in_frame_index_is_named(tmp_path, checksum):
    """New stores: the chunk's crc32c; stores made before (no crc32c over the shard's data,
    only its index): the done marker."""
    store = _store(tmp_path, checksum=checksum)
    path = next((store.path / "frame_index" / f"ep_{UNIT}").glob("c.*"))
    data = bytearray(path.read_bytes())
    data[3 * 8 + 2] ^= 0x01  # sample 3's int64
    path.write_bytes(bytes(data))
    with pytest.raises(UserError) as err:
        CacheLoader(store.path, batch_size=4)
    if checksum == "crc32c":
        _named(err, store, "fails its crc32c checksum", sample=None)
    else:
        _named(err, store, "says frame_index 65539, the unit's done marker says 3")


def test_intact_cache_reads_as_before(tmp_path):
    """The checks change nothing for a good cache: the loader's features equal the written ones."""
    from pvi_pipeline.cache.synthetic import synthetic_arrays
    from pvi_pipeline.schemas import keys

    store = _store(tmp_path, compress=True)
    unit = store.units()[1]
    want = synthetic_arrays(store.layout, unit)
    loader = CacheLoader(store.path, batch_size=2, num_workers=1)
    manifest = store.manifest().to_pylist()
    picks = [(0, i) for i, r in enumerate(manifest) if r["unit"] == UNIT][:2]
    batch = loader.read_batch(picks)
    got = batch[keys.B_VL_EMBS].numpy()
    np.testing.assert_array_equal(got, want["vl_embs"][:2])
    bits = batch[keys.B_AUX]["vjepa2"].view(__import__("torch").int16).numpy().view(np.uint16)
    np.testing.assert_array_equal(bits, want["vjepa2"][:2])
    loader.close()


# -- items 12, 13: extract's flags and --out -------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("ds") / "ds", episodes=2, length=6)


def _extract(dataset, out, *extra) -> list[str]:
    return ["extract", "--dataset", str(dataset), "--out", str(out), "--vlm", "none", "--frames", "2", *extra]


def _one_line_error(capsys, rc: int) -> str:
    err = capsys.readouterr().err.strip()
    assert rc == USER_ERROR_EXIT_CODE, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--frames", "0"),
        ("--batch-size", "0"),
        ("--anchor-stride", "0"),
        ("--pool", "0"),
        ("--lease-timeout", "0"),
    ],
)
def test_bad_numbers_are_one_line_naming_flag_and_range(tmp_path, capsys, dataset, flag, value):
    out = tmp_path / "c.zarr"
    err = _one_line_error(capsys, cli.run(_extract(dataset, out, flag, value)))
    assert f"{flag} {value}" in err and "out of range [" in err, err
    assert not out.exists()


def test_the_advice_of_a_corrupt_chunk_error_heals_the_cache(tmp_path, capsys, dataset):
    """Deleting the done marker the error names and re-running the same extract redoes that unit
    only, and the loader then reads every sample."""
    import re

    out = tmp_path / "c.zarr"
    argv = _extract(dataset, out)
    assert cli.run(argv) == 0
    chunk = next((out / "vjepa2" / "ep_00_000001").glob("c.*"))  # the unit's shard file
    intact, other = chunk.read_bytes(), sorted((out / "vjepa2" / "ep_00_000000").glob("c.*"))
    other_bytes = [f.read_bytes() for f in other]
    chunk.write_bytes(intact[:10])
    with pytest.raises(UserError) as err:
        _read_every_sample(out, aux=["vjepa2"], with_vlm=False)
    marker = Path(re.search(r"delete (\S+\.json)", str(err.value)).group(1))
    marker.unlink()
    capsys.readouterr()
    assert cli.run(argv) == 0
    assert "1 units extracted now" in capsys.readouterr().out
    _read_every_sample(out, aux=["vjepa2"], with_vlm=False)
    assert chunk.read_bytes() == intact and [f.read_bytes() for f in other] == other_bytes


def test_pool_beyond_the_patch_grid_names_the_range(tmp_path, capsys, dataset):
    err = _one_line_error(capsys, cli.run(_extract(dataset, tmp_path / "c.zarr", "--pool", "5")))
    assert "--pool 5 is out of range [1, 4]" in err, err


def test_cuda_without_cuda_is_refused_before_anything_is_written(tmp_path, capsys, dataset):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "c.zarr"
    err = _one_line_error(capsys, cli.run(_extract(dataset, out, "--device", "cuda")))
    assert "--device cuda" in err and "CUDA is not available" in err, err
    assert not out.exists()


def test_out_that_is_a_file_names_the_flag(tmp_path, capsys, dataset):
    afile = tmp_path / "notes.txt"
    afile.write_text("x")
    err = _one_line_error(capsys, cli.run(_extract(dataset, afile)))
    assert f"--out {afile}: is a file" in err, err
    err = _one_line_error(capsys, cli.run(_extract(dataset, afile / "c.zarr")))
    assert f"--out {afile / 'c.zarr'}" in err and "is a file" in err, err


def test_read_only_out_folder_is_one_line(tmp_path, capsys, dataset, monkeypatch):
    """The tests run as root, which file modes do not stop: the folder's read-only state is
    what os.access reports for it (as it does for a read-only mount, root included)."""
    folder = tmp_path / "shared"
    folder.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: Path(p) != folder and real_access(p, mode))
    err = _one_line_error(capsys, cli.run(_extract(dataset, folder / "c.zarr")))
    assert f"--out {folder / 'c.zarr'}: {folder} is not writable" in err, err
    assert list(folder.iterdir()) == []


def test_batch_size_beyond_memory_is_refused(tmp_path, capsys, dataset):
    out = tmp_path / "c.zarr"
    err = _one_line_error(capsys, cli.run(_extract(dataset, out, "--batch-size", "10000000")))
    assert "--batch-size 10000000 is out of range [1, " in err and "free" in err, err
    assert not out.exists()


def test_batch_size_bound_is_free_memory_over_window_memory(tmp_path, dataset, monkeypatch):
    from pvi_pipeline.cache import extraction as ex

    free = 64 * 2**20
    monkeypatch.setattr(ex, "available_memory", lambda device: free)
    job = ex.ExtractJob(datasets=[str(dataset)], out=str(tmp_path / "c.zarr"), vlm=None, frames=2)
    plan = ex.make_plan(job, identities=False)
    most = free // ex.window_bytes(plan.layout, len(plan.infos[0].views))
    assert 16 < most < 100000
    ex.check_batch_size(job.model_copy(update={"batch_size": most}), plan)  # the bound itself is fine
    with pytest.raises(UserError, match=f"--batch-size {most + 1} is out of range \\[1, {most}\\]"):
        ex.check_batch_size(job.model_copy(update={"batch_size": most + 1}), plan)
    with pytest.raises(UserError, match=f"range \\[1, {most // 2}\\].*per worker"):
        ex.check_batch_size(job.model_copy(update={"batch_size": most}), plan, workers=2)


# -- item 14: lease holders are more than a hostname ---------------------------------------


def _write_lease(folder: Path, **info) -> Path:
    path = folder / "unit" / "g000000.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"host": socket.gethostname(), "time": time.time(), "generation": 0} | info))
    return path


def _stat_fields(pid: int) -> list[str]:
    text = Path(f"/proc/{pid}/stat").read_text()
    return text[text.rindex(")") + 2 :].split()


needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc (Linux)")


@needs_proc
def test_live_lease_of_another_machine_with_our_hostname_is_not_taken(tmp_path):
    """Another container, same hostname, other boot id: its pid means nothing here (here it is a
    process that has exited), so only the lease's age may decide."""
    from pvi_pipeline import leases

    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    path = _write_lease(tmp_path, host_id="another-boot-id/pid:[4026531836]", pid=int(gone.stdout), start=1)
    assert leases.Leases(tmp_path, timeout_s=600).claim("unit") is None
    old = time.time() - 700
    os.utime(path, (old, old))
    assert leases.Leases(tmp_path, timeout_s=600).claim("unit") is not None  # stale: taken over


@needs_proc
def test_faked_second_host_does_not_take_our_live_lease(tmp_path, monkeypatch):
    from pvi_pipeline import leases

    mine = leases.Leases(tmp_path, timeout_s=600).claim("unit")
    assert mine is not None
    monkeypatch.setattr(leases, "host_id", lambda: "second-machine-boot-id/pid:[4026531836]")
    monkeypatch.setattr(leases, "process_start", lambda pid: None)  # no such pid over there
    assert leases.Leases(tmp_path, timeout_s=600).claim("unit") is None
    assert mine.is_current()


@needs_proc
def test_lease_of_a_reused_pid_is_taken_over_at_once(tmp_path):
    """Same host, a live pid, another start time: the holder died and its pid went to another
    process (here: this one)."""
    from pvi_pipeline import leases

    start = int(_stat_fields(os.getpid())[22 - 3])
    _write_lease(tmp_path, host_id=leases.host_id(), pid=os.getpid(), start=start - 100)
    taken = leases.Leases(tmp_path, timeout_s=600).claim("unit")
    assert taken is not None and taken.generation == 1


@needs_proc
def test_lease_of_a_just_killed_holder_is_taken_over_at_once(tmp_path):
    """A killed holder that its parent has not reaped yet (a zombie) still answers os.kill(pid, 0)."""
    from pvi_pipeline import leases

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        start = int(_stat_fields(child.pid)[22 - 3])
        _write_lease(tmp_path, host_id=leases.host_id(), pid=child.pid, start=start)
        assert leases.Leases(tmp_path, timeout_s=600).claim("unit") is None  # alive: refused
        child.kill()
        deadline = time.time() + 10
        while _stat_fields(child.pid)[0] != "Z" and time.time() < deadline:
            time.sleep(0.01)
        assert _stat_fields(child.pid)[0] == "Z"
        taken = leases.Leases(tmp_path, timeout_s=600).claim("unit")
        assert taken is not None and taken.generation == 1
    finally:
        child.kill()
        child.wait()


def test_old_style_lease_of_a_live_process_still_holds(tmp_path):
    from pvi_pipeline import leases

    _write_lease(tmp_path, pid=os.getpid())  # no host_id / start: an older version's lease
    assert leases.Leases(tmp_path, timeout_s=600).claim("unit") is None


# -- item 17: preset folders are team-readable ------------------------------------------------


def test_preset_folder_has_the_umask_mode_not_0700(tmp_path):
    from pvi_pipeline.encoders.presets import tiny_preset_dir

    old = os.umask(0o002)  # a team umask: group-writable
    try:
        folder = tiny_preset_dir("vjepa2-tiny", home=tmp_path)
    finally:
        os.umask(old)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o775, oct(folder.stat().st_mode)
    for f in folder.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) & 0o044 == 0o044, (f, oct(f.stat().st_mode))


# -- item 18: one name per encoder; VLM errors say VLM --------------------------------------


def _params(capsys, *aux: str) -> tuple[int, str, str]:
    rc = cli.run(["params", "--method", "pvi", *[a for name in aux for a in ("--aux", name)]])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_params_aux_takes_feature_names_repeatable(capsys):
    rc, both_new, err = _params(capsys, "vjepa2", "dinov2")
    assert rc == 0 and err == "", err
    assert "aux = vjepa2 + dinov2" in both_new
    rc, both_old, err = _params(capsys, "both")
    assert rc == 0 and both_old == both_new
    assert err.strip() == "warning: --aux both is an old name; use --aux vjepa2 --aux dinov2"
    rc, one_new, err = _params(capsys, "vjepa2")
    assert rc == 0 and err == "" and one_new != both_new
    rc, one_old, err = _params(capsys, "vjepa2-vitg-384")
    assert rc == 0 and one_old == one_new and len(err.strip().splitlines()) == 1 and "--aux vjepa2" in err


def test_params_unknown_aux_suggests_the_feature_name(capsys):
    rc, _, err = _params(capsys, "vjepa")
    assert rc == USER_ERROR_EXIT_CODE and "did you mean vjepa2?" in err, err


def test_vlm_error_says_vlm_and_suggests_the_closest_preset(tmp_path, capsys, dataset):
    rc = cli.run(_extract(dataset, tmp_path / "c.zarr")[:-4] + ["--frames", "2", "--vlm", "groot-n1.5"])
    err = _one_line_error(capsys, rc)
    assert "--vlm 'groot-n1.5'" in err and "not a VLM preset" in err, err
    assert "encoder" not in err.split("(did you mean")[0].lower(), err
    assert err.endswith("(did you mean vlm-groot-n1.5?)"), err


def test_unknown_encoder_suggests_the_closest_preset(tmp_path, capsys, dataset):
    err = _one_line_error(
        capsys, cli.run(_extract(dataset, tmp_path / "c.zarr", "--encoder", "vjepa2-tinny"))
    )
    assert "--encoder 'vjepa2-tinny'" in err and err.endswith("(did you mean vjepa2-tiny?)"), err
    err = _one_line_error(capsys, cli.run(_extract(dataset, tmp_path / "c.zarr", "--encoder", "vlm-tiny")))
    assert "is a VLM" in err and "--vlm vlm-tiny" in err, err


def test_probe_takes_feature_names_and_warns_on_preset_names(tmp_path, capsys):
    make_synthetic_store(
        tmp_path / "p.zarr",
        num_episodes=5,
        lengths=[6] * 5,
        env_state_dim=2,
        aux={"vjepa2": ((4, 4), "float32")},
    )
    args = [
        "probe",
        "--cache",
        str(tmp_path / "p.zarr"),
        "--target",
        "0",
        "--folds",
        "2",
        "--max-samples",
        "30",
    ]
    assert cli.run([*args, "--feature", "vjepa2-tiny"]) == 0
    out = capsys.readouterr()
    assert "| vjepa2 | flattened |" in out.out
    assert (
        out.err.strip()
        == "warning: --feature vjepa2-tiny names an encoder preset; its features are --feature vjepa2"
    )


# -- help ------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["extract", "status"])
def test_help_fits_100_columns_and_quotes_no_results(capsys, command):
    assert cli.run([command, "--help"]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= 100
    for quoted in ("measured", "1.2-1.8x", "fastest"):
        assert quoted not in text, quoted


def test_extract_options_are_grouped():
    import typer

    command = typer.main.get_command(cli.app).commands["extract"]
    panels = {p.name: getattr(p, "rich_help_panel", None) for p in command.params if p.name != "help"}
    assert all(panels.values()), [n for n, panel in panels.items() if not panel]
    assert len(set(panels.values())) >= 3
