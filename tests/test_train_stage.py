"""`train` on a real cache extracted from a small LeRobot dataset: a run that loads back, kill +
exact resume, pre-emption, a finished run re-invoked, data parallel and its exact resume (slow),
learning (slow), and the clear errors."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pvi_pipeline.errors import PREEMPTED_EXIT_CODE, Preempted, UserError
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training.checkpoint import last_checkpoint
from pvi_pipeline.training.metrics import read_metrics
from pvi_pipeline.training.run import load_run
from pvi_pipeline.training.session import train
from pvi_pipeline.training.status import run_status

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import entry_cmd, shared_base_run, shared_cache  # noqa: E402


@pytest.fixture(scope="session")
def demo_cache(tmp_path_factory) -> Path:
    return shared_cache(tmp_path_factory)


def _cfg(cache, out, **kw) -> TrainConfig:
    base = dict(
        caches=[str(cache)],
        method="base",
        out=str(out),
        steps=6,
        batch_size=4,
        lr=2e-3,
        checkpoint_every=3,
        log_every=1,
        seed=3,
        torch_threads=1,
    )
    return TrainConfig(**(base | kw))


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return last_checkpoint(run_dir / "checkpoints").load_weights()


def _cli(*args: str) -> list[str]:
    return [str(a) for a in args]


def test_base_run_writes_a_run_that_loads_back(demo_cache, tmp_path):
    out = tmp_path / "base"
    res = train(_cfg(demo_cache, out), progress=False)
    assert res.step == 6 and len(res.losses) == 6 and all(np.isfinite(res.losses))
    assert (out / "loss.png").stat().st_size > 0
    record = json.loads((out / "config.json").read_text())
    assert record["train"]["method"] == "base" and record["base"]["kind"] == "scratch"
    assert record["torch_threads"] == 1
    assert [r["step"] for r in read_metrics(out)] == list(range(1, 7))
    run = load_run(out)
    assert not run.policy.training and run.step == 6
    assert run.window["action_horizon"] == 16 and "state" in run.stats
    trained = _weights(out)
    assert all(torch.equal(trained[k], v) for k, v in run.policy.state_dict().items())
    from pvi_pipeline.cache import CacheLoader

    loader = CacheLoader([demo_cache], aux=[], batch_size=2, seed=0)
    batch = next(iter(loader))
    loader.close()
    actions = run.policy.sample(batch, steps=4)
    assert actions.shape == (2, 16, 14) and torch.isfinite(actions).all()
    text = run_status(out)
    assert "method base" in text and "step 6/6" in text and "checkpoints 3, 6" in text and "done" in text


def test_sigkill_then_resume_equals_uninterrupted_run(demo_cache, tmp_path):
    """The reference runs here, in pytest; the killed run and its resume in fresh processes whose
    thread settings differ: the trainer applies the recorded thread count, so all three agree bit
    for bit."""
    steps = 16
    ref = tmp_path / "ref"
    torch.set_num_threads(2)  # a caller's process-wide count must not leak into the run
    try:
        train(_cfg(demo_cache, ref, steps=steps), progress=False)
        assert torch.get_num_threads() == 2  # ... and the run's count does not leak out
    finally:
        torch.set_num_threads(1)

    cut = tmp_path / "cut"
    args = _cli(
        "train", "--cache", demo_cache, "--method", "base", "--out", cut, "--steps", steps,
        "--batch-size", 4, "--lr", "2e-3", "--checkpoint-every", 3, "--log-every", 1, "--seed", 3,
    )  # fmt: skip
    kill_after = random.Random().randint(4, 11)
    proc = subprocess.Popen(
        entry_cmd(*args, "--threads", "1"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        rows = read_metrics(cut)
        if rows and rows[-1]["step"] >= kill_after:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, (
        f"run ended before the kill: {proc.stderr.read().decode()[-2000:]}"
    )
    killed_at = last_checkpoint(cut / "checkpoints").step
    assert killed_at < steps

    # no --threads and another $OMP_NUM_THREADS: the resume still uses the run's recorded count
    env = os.environ | {"OMP_NUM_THREADS": "2"}
    done = subprocess.run(entry_cmd(*args, "--resume"), capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr[-2000:]

    assert [r["step"] for r in read_metrics(cut)] == list(range(1, steps + 1))
    assert [r["loss"] for r in read_metrics(cut)] == [r["loss"] for r in read_metrics(ref)]
    a, b = _weights(ref), _weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_sigterm_saves_checkpoint_and_exits_cleanly(demo_cache, tmp_path):
    out = tmp_path / "term"
    args = _cli(
        "train", "--cache", demo_cache, "--method", "base", "--out", out, "--steps", 1000,
        "--batch-size", 2, "--checkpoint-every", 1000, "--log-every", 1, "--threads", 1,
    )  # fmt: skip
    proc = subprocess.Popen(entry_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not read_metrics(out):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    # a pre-empted run is not a finished one: its own exit code, so `train && eval` stops
    assert proc.returncode == PREEMPTED_EXIT_CODE, stderr[-2000:]
    assert "pre-empted" in stdout and "--resume" in stderr
    ck = last_checkpoint(out / "checkpoints")
    assert ck is not None and 1 <= ck.step < 1000


def test_experiment_stops_at_a_preempted_train(demo_cache, tmp_path):
    """One SIGTERM during the base run ends the orchestrator with Preempted: the fine-tune
    planned after it never starts from the partial base."""
    import threading

    from pvi_pipeline.stages.experiment import Plan, Step, load_experiment, run_plan

    base, tune = tmp_path / "runs" / "base", tmp_path / "runs" / "tune"
    common = ["--cache", str(demo_cache), "--steps", "1000", "--batch-size", "2", "--threads", "1"]
    plan = Plan()
    plan.add(
        Step("base", ["train", "--method", "base", "--out", str(base), "--log-every", "1", *common], base)
    )
    plan.add(
        Step("tune", ["train", "--method", "none", "--init", str(base), "--out", str(tune), *common], tune)
    )

    def preempt_once_training() -> None:
        deadline = time.time() + 120
        while time.time() < deadline and not read_metrics(base):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    killer = threading.Thread(target=preempt_once_training, daemon=True)
    killer.start()
    with pytest.raises(Preempted, match="--resume"):
        run_plan(plan, load_experiment("quickstart"), tmp_path)
    killer.join(timeout=5)
    assert 1 <= last_checkpoint(base / "checkpoints").step < 1000
    assert not tune.exists()


def test_second_writer_on_one_run_dir_is_refused(demo_cache, tmp_path):
    """Two trains on one --out: the second is refused with the holder named, touching nothing;
    once the holder is killed (provably gone on this host), a resume takes over at once."""
    out = tmp_path / "shared"
    args = _cli(
        "train", "--cache", demo_cache, "--method", "base", "--out", out, "--steps", 1000,
        "--batch-size", 2, "--checkpoint-every", 2, "--log-every", 1, "--threads", 1,
    )  # fmt: skip
    proc = subprocess.Popen(entry_cmd(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and last_checkpoint(out / "checkpoints") is None:
            time.sleep(0.05)
        config = (out / "config.json").read_bytes()
        with pytest.raises(UserError, match=f"another train run is writing here .*pid {proc.pid}"):
            train(_cfg(demo_cache, out, steps=1000, checkpoint_every=2), resume=True, progress=False)
        with pytest.raises(UserError, match="another train run"):
            train(_cfg(demo_cache, out, steps=1000), overwrite=True, progress=False)
        assert (out / "config.json").read_bytes() == config and proc.poll() is None
    finally:
        proc.kill()
        proc.wait(timeout=30)
    stopped = last_checkpoint(out / "checkpoints").step
    result = train(_cfg(demo_cache, out, steps=stopped + 2, checkpoint_every=2), stop_after=stopped + 1,
                   resume=False, overwrite=True, progress=False)  # fmt: skip
    assert result.step == stopped + 1
    assert not (tmp_path / ".shared.lock").exists()  # released and cleaned


@pytest.mark.parametrize("method", ["base", "pvi"])
def test_two_thread_runs_are_identical(demo_cache, tmp_path, tmp_path_factory, method):
    """The same run twice at 2 torch threads gives the same bits. Indexing per-embodiment weights
    (W[cat_ids]) made them drift apart by ~1e-7 from step 10 under load: its backward's CPU
    scatter-add sums in thread-timing order."""
    init = {"init": str(shared_base_run(tmp_path_factory))} if method == "pvi" else {}
    runs = []
    for name in ("a", "b"):
        cfg = _cfg(demo_cache, tmp_path / name, method=method, steps=12, checkpoint_every=12,
                   batch_size=16, torch_threads=2, **init)  # fmt: skip
        train(cfg, progress=False)
        runs.append(_weights(tmp_path / name))
    a, b = runs
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["loss"] for r in read_metrics(tmp_path / "a")] == [
        r["loss"] for r in read_metrics(tmp_path / "b")
    ]


def test_disk_full_at_a_checkpoint_names_it_and_keeps_the_last_one(demo_cache, tmp_path, monkeypatch):
    """ENOSPC while saving step 4 (injected: no small disk to fill here): the error names the
    checkpoint and the intact previous one, no temp folder is left, and --resume continues."""
    import errno

    import pvi_pipeline.training.checkpoint as checkpoint

    out = tmp_path / "full"
    real_save, calls = checkpoint.save_file, []

    def save_until_full(tensors, path, *a, **kw):
        calls.append(path)
        if len(calls) == 4:  # two files a checkpoint: step 4's training state
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(tensors, path, *a, **kw)

    monkeypatch.setattr(checkpoint, "save_file", save_until_full)
    with pytest.raises(UserError, match=r"000004: cannot write the checkpoint of step 4 .*000002 is intact"):
        train(_cfg(demo_cache, out, steps=6, checkpoint_every=2), progress=False)
    assert not list((out / "checkpoints").glob(".tmp-*"))
    monkeypatch.setattr(checkpoint, "save_file", real_save)
    assert train(_cfg(demo_cache, out, steps=6, checkpoint_every=2), resume=True, progress=False).step == 6


def test_resume_skips_a_truncated_checkpoint(demo_cache, tmp_path, capsys):
    """A torn training state in the newest checkpoint: --resume says so and continues from the
    previous intact one, ending where an uninterrupted run ends."""
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    train(_cfg(demo_cache, ref, steps=9), progress=False)
    train(_cfg(demo_cache, cut, steps=9), stop_after=6, progress=False)
    torn = cut / "checkpoints" / "000006" / "training_state.safetensors"
    torn.write_bytes(torn.read_bytes()[:100])

    result = train(_cfg(demo_cache, cut, steps=9), resume=True, progress=False)
    assert result.step == 9
    assert f"{torn.parent}: cannot resume from it" in capsys.readouterr().err
    assert [r["step"] for r in read_metrics(cut)] == list(range(1, 10))
    a, b = _weights(ref), _weights(cut)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_of_a_finished_run_says_so_and_changes_nothing(demo_cache, tmp_path, monkeypatch):
    import typer
    from typer.testing import CliRunner

    from pvi_pipeline.stages.train import command

    out = tmp_path / "fin"
    train(_cfg(demo_cache, out, steps=3), progress=False)
    files = sorted(p for p in out.rglob("*") if p.is_file())
    stamps = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in files}

    app = typer.Typer()
    app.command("train")(command)
    app.command("noop")(lambda: None)
    args = _cli(
        "train", "--cache", demo_cache, "--method", "base", "--out", out, "--steps", 3, "--batch-size", 4,
        "--lr", "2e-3", "--checkpoint-every", 3, "--log-every", 1, "--seed", 3, "--resume",
    )  # fmt: skip
    t0 = time.perf_counter()
    res = CliRunner().invoke(app, args)
    took = time.perf_counter() - t0
    assert res.exit_code == 0, res.output
    assert "already complete at step 3/3" in res.output
    assert sorted(p for p in out.rglob("*") if p.is_file()) == files
    assert all((p.stat().st_mtime_ns, p.read_bytes()) == stamps[p] for p in files)
    print(f"--resume of a finished run: {took:.2f} s")
    # asking for more steps is a different run: refused, not silently extended
    with pytest.raises(UserError, match="steps: run 3 vs now 5"):
        train(_cfg(demo_cache, out, steps=5), resume=True, progress=False)
    # the same cache given relative to the working directory is the same run
    monkeypatch.chdir(Path(demo_cache).parent)
    again = train(_cfg(Path(demo_cache).name, out, steps=3), resume=True, progress=False)
    assert again.already_complete and again.step == 3


# ---- slow: data parallel, learning --------------------------------------------------------


@pytest.mark.slow
def test_two_process_data_parallel_matches_one_process(demo_cache, tmp_path):
    common = _cli(
        "--cache", demo_cache, "--method", "base", "--steps", 6, "--batch-size", 8,
        "--checkpoint-every", 6, "--log-every", 1, "--dropout", 0, "--threads", 1,
    )  # fmt: skip
    one = subprocess.run(
        entry_cmd("train", *common, "--out", str(tmp_path / "one")), capture_output=True, text=True
    )
    assert one.returncode == 0, one.stderr[-2000:]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    two = subprocess.run(
        torchrun + [str(entry_cmd()[1]), "train", *common, "--out", str(tmp_path / "two")],
        capture_output=True,
        text=True,
    )
    assert two.returncode == 0, two.stderr[-3000:]
    l1 = [r["loss"] for r in read_metrics(tmp_path / "one")]
    l2 = [r["loss"] for r in read_metrics(tmp_path / "two")]
    np.testing.assert_allclose(l2, l1, rtol=1e-4, atol=1e-5)
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-4, atol=1e-5)


_DDP_WORKER = """
import json, sys
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training.session import train
spec = json.loads(sys.argv[1])
train(TrainConfig(**spec["cfg"]), stop_after=spec["stop_after"], resume=spec["resume"], progress=False)
"""


@pytest.mark.slow  # 85-110 s on 2 busy cores: three torchrun launches
def test_two_process_resume_equals_uninterrupted_two_process_run(demo_cache, tmp_path):
    """DDP on 2 gloo ranks: a run stopped after step 5 whose newest checkpoint is then lost (as
    if killed between checkpoints 3 and 6), resumed from step 3, ends bit for bit where an
    uninterrupted 2-rank run ends (per-rank loader, RNG and dropout state; DDP wraps after the
    restore)."""
    worker = tmp_path / "ddp_worker.py"
    worker.write_text(_DDP_WORKER)
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]

    def torchrun_train(out: Path, stop_after: int | None = None, resume: bool = False) -> None:
        cfg = dict(caches=[str(demo_cache)], method="base", out=str(out), steps=8, batch_size=8,
                   lr=2e-3, checkpoint_every=3, log_every=1, seed=3, torch_threads=1)  # fmt: skip
        spec = json.dumps({"cfg": cfg, "stop_after": stop_after, "resume": resume})
        done = subprocess.run(torchrun + [str(worker), spec], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-3000:]

    ref, cut = tmp_path / "ref", tmp_path / "cut"
    torchrun_train(ref)
    torchrun_train(cut, stop_after=5)
    shutil.rmtree(cut / "checkpoints" / "000005")  # lost: the resume starts from step 3
    assert [r["step"] for r in read_metrics(cut)] == list(range(1, 6))
    torchrun_train(cut, resume=True)

    assert [r["step"] for r in read_metrics(cut)] == list(range(1, 9))
    assert [r["loss"] for r in read_metrics(cut)] == [r["loss"] for r in read_metrics(ref)]
    a, b = _weights(ref), _weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_base_run_drives_loss_down(demo_cache, tmp_path):
    res = train(
        _cfg(demo_cache, tmp_path / "learn", steps=100, batch_size=16, dropout=0.0, checkpoint_every=100),
        progress=False,
    )
    first, last = np.mean(res.losses[:10]), np.mean(res.losses[-10:])
    print(f"base loss: first 10 steps {first:.3f} -> last 10 steps {last:.3f} ({last / first:.2f}x)")
    assert last < 0.85 * first  # measured 0.74x at 100 steps on 3 episodes (fresh noise each step)


# ---- clear errors, before any work ----------------------------------------------------------


def test_aux_method_with_encoder_the_cache_lacks(demo_cache, tmp_path_factory, tmp_path):
    base = shared_base_run(tmp_path_factory)
    out = tmp_path / "pvi"
    with pytest.raises(UserError, match=r"dinov2.*vjepa2"):
        train(_cfg(demo_cache, out, method="pvi", init=str(base), aux=["dinov2"]), progress=False)
    assert not out.exists()  # nothing written


def test_init_base_trained_on_another_vlm_is_refused(demo_cache, tmp_path):
    from pvi_pipeline.cache.synthetic import make_synthetic_store

    other = tmp_path / "other.zarr"
    make_synthetic_store(other, vlm=((8, 64), "float32"), aux={"vjepa2": ((12, 64), "float32")})
    base = tmp_path / "base_other"
    train(_cfg(other, base, steps=1, checkpoint_every=1), progress=False)
    with pytest.raises(UserError, match="VLM"):
        train(_cfg(demo_cache, tmp_path / "ft", method="none", init=str(base)), progress=False)


def test_empty_manifest_is_refused(tmp_path):
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.cache.synthetic import synthetic_layout, synthetic_units

    empty = tmp_path / "empty.zarr"
    CacheStore.create(empty, synthetic_layout(), {"state": {}, "action": {}}, synthetic_units(2))
    with pytest.raises(UserError, match="no committed samples"):
        train(_cfg(empty, tmp_path / "r"), progress=False)


def test_run_dir_flags(demo_cache, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "something").write_text("x")
    with pytest.raises(UserError, match="holds no run.*--overwrite"):  # not a run: nothing to --resume
        train(_cfg(demo_cache, out), progress=False)
    with pytest.raises(UserError, match="exclusive"):
        train(_cfg(demo_cache, out), resume=True, overwrite=True, progress=False)
    with pytest.raises(UserError, match="nothing to resume"):
        train(_cfg(demo_cache, tmp_path / "new"), resume=True, progress=False)
    with pytest.raises(ValueError, match="--init"):
        _cfg(demo_cache, out, method="pvi")


def test_resume_with_another_thread_count_is_refused(demo_cache, tmp_path):
    out = tmp_path / "thr"
    train(_cfg(demo_cache, out, steps=3, checkpoint_every=1), stop_after=1, progress=False)
    with pytest.raises(UserError, match="--threads 2.*trained with 1"):
        train(
            _cfg(demo_cache, out, steps=3, checkpoint_every=1, torch_threads=2), resume=True, progress=False
        )


def test_log_tensorboard_writes_the_metrics_scalars_and_a_summary_first(demo_cache, tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "tb_run"
    res = train(_cfg(demo_cache, out, log="tensorboard", steps=4, log_every=2), progress=True)
    printed = capsys.readouterr().out
    from pvi_pipeline.training.summary import _count

    trainable = sum(v.numel() for v in _weights(out).values())  # a base run saves its trainable set
    assert f"train base (tiny preset) -> {out}" in printed and "samples from" in printed
    assert f"params    {_count(trainable)} trainable of" in printed
    assert "4 steps x batch 4" in printed and "metrics.jsonl + tb/" in printed
    assert res.step == 4
    events = EventAccumulator(str(out / "tb")).Reload()
    rows = read_metrics(out)
    loss = events.Scalars("train/loss")
    assert [e.step for e in loss] == [r["step"] for r in rows] == [2, 4]
    np.testing.assert_allclose([e.value for e in loss], [r["loss"] for r in rows], rtol=1e-6)
    assert {"train/lr", "train/grad_norm"} <= set(events.Tags()["scalars"])
    # without the flag: metrics.jsonl only
    train(_cfg(demo_cache, tmp_path / "plain", steps=2), progress=False)
    assert not (tmp_path / "plain" / "tb").exists()


def test_log_tensorboard_without_the_package_says_how_to_install_it(monkeypatch):
    from pvi_pipeline.training.metrics import check_tensorboard

    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import tensorboard -> ImportError
    with pytest.raises(UserError, match=r"pvi-pipeline\[tensorboard\]"):
        check_tensorboard()


def test_focus_frames_are_recorded_and_sampled(demo_cache, tmp_path):
    from pvi_pipeline.schemas.run import parse_frame_range
    from pvi_pipeline.training import distributed
    from pvi_pipeline.training.run import read_record
    from pvi_pipeline.training.session import make_loader

    out = tmp_path / "focus"
    train(_cfg(demo_cache, out, steps=2, focus_frames=(0, 2), focus_repeat=5), progress=False)
    record = read_record(out)
    assert record.train.focus_frames == (0, 2) and record.train.focus_repeat == 5
    loader = make_loader(record.train, record, distributed.DistInfo(0, 1, 0), background=False)
    plain = make_loader(_cfg(demo_cache, out), record, distributed.DistInfo(0, 1, 0), background=False)
    share = {
        name: np.mean([f < 2 for k in range(40) for _, f in _ids_of(ld, k)])
        for name, ld in (("focus", loader), ("plain", plain))
    }
    assert share["focus"] > 2.5 * share["plain"] > 0  # frames 0-1 drawn 5x as often
    assert parse_frame_range("84:112") == (84, 112)
    with pytest.raises(UserError, match="START:END"):
        parse_frame_range("84")
    with pytest.raises(ValueError, match="start < end"):
        _cfg(demo_cache, out, focus_frames=(9, 3))


def _ids_of(loader, k):
    src = loader.sources
    return [(src[c].ram["episode_index"][i], src[c].ram["frame_index"][i]) for c, i in loader.samples(k)]


def test_vl_positions_base_sizes_them_from_the_cache_and_fine_tunes_inherit_them(demo_cache, tmp_path):
    from pvi_pipeline.cache.store import CacheStore
    from pvi_pipeline.training.run import read_record

    tokens = CacheStore.open(demo_cache).features["vl_embs"][0][0]
    base = tmp_path / "base"
    train(_cfg(demo_cache, base, steps=2, vl_positions=True), progress=False)
    record = read_record(base)
    assert record.train.vl_positions and record.head["vl_positions"] == tokens
    assert _weights(base)["vl_position_embedding.weight"].shape[0] == tokens
    tuned = tmp_path / "none"
    train(_cfg(demo_cache, tuned, method="none", init=str(base), steps=1, checkpoint_every=1), progress=False)
    assert load_run(tuned).policy.head.cfg.vl_positions == tokens
    with pytest.raises(ValueError, match="--vl-positions shapes a base run"):
        _cfg(demo_cache, tuned, method="none", init=str(base), vl_positions=True)
