"""Issue 31, the train side: nothing silently wrong. A non-finite step stops with its step, samples
and last good checkpoint; weights are checked against their recorded sha256; a resume on a changed
sample set is refused; no pickle is loaded; Ctrl-C saves; clear one-line errors for bad caches,
devices, folders and batch sizes; a `--help` that fits 100 columns."""

from __future__ import annotations

import hashlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pvi_pipeline import cli
from pvi_pipeline.errors import PREEMPTED_EXIT_CODE, USER_ERROR_EXIT_CODE, UserError
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training.checkpoint import last_checkpoint, list_checkpoints
from pvi_pipeline.training.metrics import read_metrics
from pvi_pipeline.training.session import train

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import write_learnable_dataset  # noqa: E402

SEED = 3
BATCH = 4


def _synthetic_cache(path: Path, *, nan_at: tuple[int, int] | None = None, committed: int | None = None):
    """A 4-episode synthetic cache (38 samples). nan_at=(episode, sample): a NaN in that sample's
    state; committed: write only the first N units (a cache still being extracted)."""
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.cache.synthetic import synthetic_arrays, synthetic_layout, synthetic_units
    from pvi_pipeline.schemas.keys import ACTION_DIM, STATE_DIM

    layout = synthetic_layout(vlm=((8, 16), "float32"), aux={"vjepa2": ((12, 8), "float32")})
    units = synthetic_units(4)
    stats = {
        "state": {"min": [-2.0] * STATE_DIM, "max": [2.0] * STATE_DIM},
        "action": {"min": [-2.0] * ACTION_DIM, "max": [2.0] * ACTION_DIM},
    }
    store = CacheStore.create(path, layout, stats, units)
    for unit in units[:committed]:
        arrays = synthetic_arrays(layout, unit)
        if nan_at is not None and unit.episode_index == nan_at[0]:
            arrays["state"][nan_at[1], 0] = np.nan
        store.write_unit(unit, arrays)
    store.rebuild_manifest()
    return store, layout, units


def _commit_unit(store, layout, unit) -> None:
    from pvi_pipeline.cache.synthetic import synthetic_arrays

    store.write_unit(unit, synthetic_arrays(layout, unit))
    store.rebuild_manifest()


def _cfg(cache, out, **kw) -> TrainConfig:
    base = dict(caches=[str(cache)], method="base", out=str(out), steps=6, batch_size=BATCH, lr=2e-3,
                checkpoint_every=2, log_every=1, seed=SEED, torch_threads=1)  # fmt: skip
    return TrainConfig(**(base | kw))


def _train_argv(cache, out, *extra) -> list[str]:
    return [
        "train", "--cache", str(cache), "--method", "base", "--out", str(out), "--batch-size", str(BATCH),
        "--lr", "2e-3", "--checkpoint-every", "2", "--log-every", "1", "--seed", str(SEED), "--threads", "1",
        *[str(e) for e in extra],
    ]  # fmt: skip


def _run(argv, capsys) -> tuple[int, str, str]:
    rc = cli.run([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


@pytest.fixture()
def cache(tmp_path) -> Path:
    _synthetic_cache(tmp_path / "cache.zarr")
    return tmp_path / "cache.zarr"


# ---- 1: a non-finite step stops training ----------------------------------------------------


def _first_step_with_nan(cache: Path) -> int:
    """The optimizer step whose batch first holds the NaN sample, from the loader itself."""
    from pvi_pipeline.cache import CacheLoader

    loader = CacheLoader([cache], aux=[], batch_size=BATCH, seed=SEED)
    try:
        for k in range(100):
            if not torch.isfinite(next(loader)["state"]).all():
                return k + 1
    finally:
        loader.close()
    raise AssertionError("the NaN sample is never drawn")


def test_nan_in_the_cache_stops_training_naming_step_samples_and_checkpoint(tmp_path, capsys, monkeypatch):
    """The backstop behind the cache's own value checks: a NaN that gets past them (here: with
    them switched off) stops training at the first step that reads it."""
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.training.status import run_status

    monkeypatch.setattr(CacheStore, "_check_values", lambda *a, **kw: None, raising=False)
    cache = tmp_path / "nan.zarr"
    _synthetic_cache(cache, nan_at=(2, 3))
    bad_step = _first_step_with_nan(cache)
    assert bad_step > 2, "fixture: the NaN must come after the first checkpoint (step 2)"
    out = tmp_path / "run"
    rc, stdout, err = _run(_train_argv(cache, out, "--steps", 60), capsys)

    assert rc == USER_ERROR_EXIT_CODE, err
    assert "done" not in stdout
    good = last_checkpoint(out / "checkpoints")
    assert good is not None and good.step < bad_step
    assert all(c.step < bad_step for c in list_checkpoints(out / "checkpoints"))  # no NaN checkpoint
    assert all(torch.isfinite(t).all() for t in good.load_weights().values())
    message = err.strip().splitlines()[-1]
    assert f"step {bad_step}:" in message
    assert "episode 2 frame 3" in message and "unit 00_000002" in message and str(cache) in message
    assert "in state" in message  # which input of which sample is not finite
    assert f"last good checkpoint is {good.path} (step {good.step})" in message
    # `status` reports the failure, never "done"
    status = run_status(out)
    assert f"FAILED at step {bad_step}" in status and "done" not in status
    rc, stdout, _ = _run(["status", out], capsys)
    assert rc == 0 and "FAILED" in stdout


def test_a_diverging_run_stops_at_its_first_non_finite_step(cache, tmp_path, capsys):
    out = tmp_path / "run"
    rc, stdout, err = _run(
        _train_argv(cache, out, "--steps", 30, "--lr", "1e30", "--checkpoint-every", 1), capsys
    )
    assert rc == USER_ERROR_EXIT_CODE, err
    assert "done" not in stdout
    logged = [r["step"] for r in read_metrics(out)]
    bad_step = logged[-1] + 1  # every finite step is logged (--log-every 1), the bad one is not
    assert logged == list(range(1, bad_step)) and bad_step < 30
    assert last_checkpoint(out / "checkpoints").step == bad_step - 1
    message = err.strip().splitlines()[-1]
    assert f"step {bad_step}:" in message and "every input is finite" in message
    assert "lower --lr" in message and "unit 00_0000" in message


# ---- 2: weights are checked against their recorded sha256 ------------------------------------


def _flip_last_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # the last tensor's data, not the header: safetensors still opens it
    path.write_bytes(bytes(data))


def test_a_flipped_byte_in_the_weights_is_refused_by_eval_init_and_resume(cache, tmp_path, capsys):
    from pvi_pipeline.training.run import load_run

    out = tmp_path / "base"
    train(_cfg(cache, out, steps=4), stop_after=2, progress=False)
    model = last_checkpoint(out / "checkpoints").model_file
    expected = hashlib.sha256(model.read_bytes()).hexdigest()
    _flip_last_byte(model)
    actual = hashlib.sha256(model.read_bytes()).hexdigest()

    with pytest.raises(UserError) as err:
        load_run(out)
    assert str(model) in str(err.value) and expected in str(err.value) and actual in str(err.value)

    tune = ["train", "--cache", cache, "--method", "none", "--init", out, "--out", tmp_path / "ft",
            "--steps", 1, "--batch-size", BATCH, "--threads", 1]  # fmt: skip
    rc, _, stderr = _run(tune, capsys)
    assert rc == USER_ERROR_EXIT_CODE and str(model) in stderr and expected in stderr
    assert not (tmp_path / "ft").exists()

    rc, _, stderr = _run(_train_argv(cache, out, "--steps", 4, "--resume"), capsys)
    assert rc == USER_ERROR_EXIT_CODE and str(model) in stderr and actual in stderr
    assert last_checkpoint(out / "checkpoints").step == 2  # nothing trained on the damaged weights


def test_a_deleted_final_checkpoint_is_refused_not_replaced_by_an_older_step(cache, tmp_path):
    """eval / serve must use the weights `last` names: when those are gone, an older step is not
    silently evaluated in their place (--resume may still start from it)."""
    from pvi_pipeline.training.checkpoint import require_checkpoint
    from pvi_pipeline.training.run import load_run

    out = tmp_path / "run"
    train(_cfg(cache, out, steps=4), progress=False)
    final = last_checkpoint(out / "checkpoints")
    assert final.step == 4
    final.model_file.unlink()
    for load in (load_run, require_checkpoint):
        with pytest.raises(UserError, match="checkpoints/last names step 4, but its files are missing"):
            load(out)
    assert last_checkpoint(out / "checkpoints").step == 2  # what --resume falls back to


def test_a_checkpoint_without_recorded_hashes_still_loads_with_one_warning(cache, tmp_path, capsys):
    from pvi_pipeline.training.run import load_run

    out = tmp_path / "old"
    train(_cfg(cache, out, steps=2), progress=False)
    ckpt = last_checkpoint(out / "checkpoints")
    (ckpt.path / "checksums.json").unlink()
    capsys.readouterr()
    run = load_run(out)
    load_run(out)
    warnings = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert run.step == 2 and len(warnings) == 1 and str(ckpt.path) in warnings[0]


# ---- 4: a resume on a changed committed sample set ------------------------------------------


def test_resume_on_a_grown_cache_is_refused_unless_accepted(tmp_path, capsys):
    from pvi_pipeline.training.run import read_record

    cache = tmp_path / "partial.zarr"
    store, layout, units = _synthetic_cache(cache, committed=3)  # 5 + 8 + 11 = 24 samples
    out = tmp_path / "run"
    train(_cfg(cache, out, steps=4), stop_after=2, progress=False)
    _commit_unit(store, layout, units[3])  # extract finished the 4th episode (14 samples)

    rc, _, err = _run(_train_argv(cache, out, "--steps", 4, "--resume"), capsys)
    assert rc == USER_ERROR_EXIT_CODE
    assert str(cache.resolve()) in err and "24 samples in 3 episodes then, 38 in 4 now" in err
    assert "--accept-cache-change" in err
    assert last_checkpoint(out / "checkpoints").step == 2
    assert read_record(out).caches[0].samples == 24  # the refusal changed nothing

    rc, _, err = _run(_train_argv(cache, out, "--steps", 4, "--resume", "--accept-cache-change"), capsys)
    assert rc == 0, err
    assert last_checkpoint(out / "checkpoints").step == 4
    assert read_record(out).caches[0].samples == 38  # the record follows: a later resume needs no flag


# ---- 8: no pickle ---------------------------------------------------------------------------


class _Payload:
    """Pickles to a call that writes a marker file: what a crafted state file would run."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_pickle_as_the_training_state_does_not_run(cache, tmp_path, capsys):
    out = tmp_path / "run"
    train(_cfg(cache, out, steps=6), stop_after=4, progress=False)
    newest = last_checkpoint(out / "checkpoints")
    marker = tmp_path / "pwned"
    for f in newest.path.glob("training_state*"):
        f.unlink()
    torch.save({"step": 4, "x": _Payload(marker)}, newest.path / "training_state.pt")

    rc, _, err = _run(_train_argv(cache, out, "--steps", 6, "--resume"), capsys)
    assert not marker.exists()
    assert rc == 0, err  # the crafted checkpoint is skipped, the previous one resumes
    assert f"{newest.path}: cannot resume from it" in err
    assert [r["step"] for r in read_metrics(out)] == list(range(1, 7))


def test_an_old_pickled_training_state_still_resumes_exactly(cache, tmp_path):
    """Decision: a training_state.pt from before loads with torch's weights-only unpickler and
    numpy's array types allowed; the resume is still bit for bit."""
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    train(_cfg(cache, ref, steps=6), progress=False)
    train(_cfg(cache, cut, steps=6), stop_after=4, progress=False)
    ckpt = last_checkpoint(cut / "checkpoints")
    state = ckpt.load_training_state()
    assert isinstance(state["rng"][0]["numpy"][1], np.ndarray)  # numpy's RNG key: the allow-list case
    torch.save(state, ckpt.path / "training_state.pt")  # the old format
    (ckpt.path / "training_state.safetensors").unlink()
    (ckpt.path / "checksums.json").unlink()

    assert train(_cfg(cache, cut, steps=6), resume=True, progress=False).step == 6
    assert [r["loss"] for r in read_metrics(cut)] == [r["loss"] for r in read_metrics(ref)]
    a = last_checkpoint(ref / "checkpoints").load_weights()
    b = last_checkpoint(cut / "checkpoints").load_weights()
    assert all(torch.equal(a[k], b[k]) for k in a)


# ---- 10: Ctrl-C saves a checkpoint ----------------------------------------------------------


def test_ctrl_c_saves_a_checkpoint_and_exits_75(cache, tmp_path):
    out = tmp_path / "run"
    argv = _train_argv(cache, out, "--steps", 1000, "--checkpoint-every", 1000)
    proc = subprocess.Popen(
        [sys.executable, "-m", "pvi_pipeline", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while time.time() < deadline and len(read_metrics(out)) < 3 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == PREEMPTED_EXIT_CODE, stderr[-2000:]
    ckpt = last_checkpoint(out / "checkpoints")
    assert ckpt is not None and 3 <= ckpt.step < 1000
    assert "Ctrl-C" in stderr and "--resume" in stderr


# ---- 11: a cache without VLM tokens ---------------------------------------------------------


def test_a_cache_extracted_with_vlm_none_is_refused_up_front(tmp_path, capsys):
    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import run

    dataset = write_learnable_dataset(tmp_path / "ds", episodes=1, length=6)
    threads = torch.get_num_threads()
    job = ExtractJob(datasets=[str(dataset)], out=str(tmp_path / "novlm.zarr"), encoders=["vjepa2-tiny"],
                     vlm=None, frames=2)  # fmt: skip
    assert run(job, progress=False)[1] == 0
    torch.set_num_threads(threads)
    out = tmp_path / "run"
    rc, _, err = _run(_train_argv(tmp_path / "novlm.zarr", out, "--steps", 1), capsys)
    assert rc == USER_ERROR_EXIT_CODE, err
    assert str(tmp_path / "novlm.zarr") in err and "--vlm none" in err and "re-extract it with a VLM" in err
    assert "Traceback" not in err and not out.exists()


# ---- 12: disk full, a missing device, --out a file ------------------------------------------


def test_a_full_disk_in_safetensors_names_the_intact_checkpoint(cache, tmp_path, capsys, monkeypatch):
    from safetensors import SafetensorError

    import pvi_pipeline.training.checkpoint as checkpoint

    real_save = checkpoint.save_file

    def full_at_step_4(tensors, path, *a, **kw):
        if ".tmp-000004" in str(path):
            raise SafetensorError("Error while serializing: IoError(Os { code: 28, kind: StorageFull })")
        return real_save(tensors, path, *a, **kw)

    monkeypatch.setattr(checkpoint, "save_file", full_at_step_4)
    rc, _, err = _run(_train_argv(cache, tmp_path / "run", "--steps", 6), capsys)
    assert rc == USER_ERROR_EXIT_CODE, err
    assert "cannot write the checkpoint of step 4" in err and "checkpoint 000002 is intact" in err
    assert "--resume" in err and "Traceback" not in err


def test_device_cuda_without_cuda_is_refused_before_anything_is_written(cache, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    rc, _, err = _run(_train_argv(cache, tmp_path / "run", "--steps", 1, "--device", "cuda"), capsys)
    assert rc == USER_ERROR_EXIT_CODE and "--device cuda" in err and "CUDA is not available" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache.zarr"]  # no run dir, no lock


def test_out_pointing_at_a_file_is_one_line(cache, tmp_path, capsys):
    target = tmp_path / "file.txt"
    target.write_text("x")
    rc, _, err = _run(_train_argv(cache, target, "--steps", 1), capsys)
    assert rc == USER_ERROR_EXIT_CODE and err.count("\n") == 1
    assert f"--out {target}: is a file" in err and target.read_text() == "x"


# ---- 13: batch sizes ------------------------------------------------------------------------


def test_a_batch_larger_than_the_training_set_is_refused(cache, tmp_path, capsys, monkeypatch):
    rc, _, err = _run(_train_argv(cache, tmp_path / "run", "--steps", 1, "--batch-size", 39), capsys)
    assert rc == USER_ERROR_EXIT_CODE and "--batch-size 39 is out of range [1, 38]" in err
    assert "38 committed samples" in err and not (tmp_path / "run").exists()
    import pvi_pipeline.training.session as session

    monkeypatch.setattr(session, "MAX_BATCH_SIZE", 16)  # the stated bound, below this cache's size
    rc, _, err = _run(_train_argv(cache, tmp_path / "run", "--steps", 1, "--batch-size", 20), capsys)
    assert rc == USER_ERROR_EXIT_CODE and "--batch-size 20 is out of range [1, 16]" in err


# ---- 18: re-run refusal, CPU defaults, help ---------------------------------------------------


def test_rerunning_a_run_says_resume_continues_and_overwrite_starts_over(cache, tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(_train_argv(cache, out, "--steps", 2), capsys)[0] == 0
    rc, _, err = _run(_train_argv(cache, out, "--steps", 2), capsys)
    assert rc == USER_ERROR_EXIT_CODE
    assert "last checkpoint at step 2 of 2" in err
    assert "--resume to continue it" in err and "--overwrite to delete it and start over" in err
    other = tmp_path / "notes"
    other.mkdir()
    (other / "todo.txt").write_text("x")
    rc, _, err = _run(_train_argv(cache, other, "--steps", 2), capsys)
    assert rc == USER_ERROR_EXIT_CODE and "holds no run" in err and "--resume" not in err


def test_train_defaults_fit_a_cpu():
    import inspect

    from pvi_pipeline.stages.train import command

    params = inspect.signature(command).parameters
    assert params["steps"].default.default == 2000 and "paper: 20000" in params["steps"].default.help
    assert params["device"].default.default == "cpu"
    assert inspect.signature(train).parameters["device"].default == "cpu"


def test_train_help_fits_100_columns_with_whole_flag_names(capsys, monkeypatch):
    import typer

    monkeypatch.setenv("COLUMNS", "100")
    assert cli.run(["train", "--help"]) == 0
    text = capsys.readouterr().out
    assert max(len(line) for line in text.splitlines()) <= 100
    command = typer.main.get_command(cli.app).commands["train"]
    flags = [o for p in command.params for o in (*p.opts, *p.secondary_opts) if o.startswith("--")]
    cut = [f for f in flags if not re.search(rf"(?<![\w-]){re.escape(f)}(?![\w-])", text)]
    assert not cut, f"flags cut or missing in --help: {cut}"
    assert "docs/results.md" not in text and "Measured" not in text  # help explains, never quotes results


# ---- --aux takes the feature name -------------------------------------------------------------


def test_aux_preset_name_means_its_feature_with_a_warning(cache, tmp_path, capsys):
    from pvi_pipeline.training.run import read_record

    base = tmp_path / "base"
    train(_cfg(cache, base, steps=1, checkpoint_every=1), progress=False)
    out = tmp_path / "pvi"
    argv = ["train", "--cache", cache, "--method", "pvi", "--init", base, "--out", out, "--aux", "vjepa2-tiny",
            "--plain-projector",  # the synthetic encoder spec has no token layout
            "--steps", 1, "--batch-size", BATCH, "--threads", 1]  # fmt: skip
    rc, _, err = _run(argv, capsys)
    assert rc == 0, err
    assert "--aux vjepa2-tiny names an encoder preset" in err
    assert read_record(out).aux == ["vjepa2"] and read_record(out).train.aux == ["vjepa2"]
