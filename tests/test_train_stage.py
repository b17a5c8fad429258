"""`train` on a real cache extracted from a small LeRobot dataset: learning, kill + exact resume,
data parallel, load_run, status, and the clear errors."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pvi_pipeline.errors import UserError
from pvi_pipeline.schemas.run import TrainConfig
from pvi_pipeline.training.checkpoint import last_checkpoint
from pvi_pipeline.training.metrics import read_metrics
from pvi_pipeline.training.run import load_run
from pvi_pipeline.training.session import train
from pvi_pipeline.training.status import run_status

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import entry_cmd, extract_cache, write_learnable_dataset  # noqa: E402


@pytest.fixture(scope="module")
def demo_cache(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demo")
    return extract_cache(write_learnable_dataset(root / "ds"), root / "cache.zarr")


def _cfg(cache, out, **kw) -> TrainConfig:
    base = dict(
        caches=[str(cache)],
        method="base",
        out=str(out),
        steps=24,
        batch_size=8,
        lr=2e-3,
        checkpoint_every=4,
        log_every=1,
        seed=3,
    )
    return TrainConfig(**(base | kw))


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return last_checkpoint(run_dir / "checkpoints").load_weights()


def test_base_run_drives_loss_down_and_loads(demo_cache, tmp_path):
    out = tmp_path / "base"
    res = train(
        _cfg(demo_cache, out, steps=100, batch_size=16, dropout=0.0, checkpoint_every=100, log_every=10),
        progress=False,
    )
    first, last = np.mean(res.losses[:10]), np.mean(res.losses[-10:])
    print(f"base loss: first 10 steps {first:.3f} -> last 10 steps {last:.3f} ({last / first:.2f}x)")
    assert last < 0.85 * first  # measured 0.74x at 100 steps (flow-matching loss, fresh noise each step)
    assert (out / "loss.png").stat().st_size > 0
    record = json.loads((out / "config.json").read_text())
    assert record["train"]["method"] == "base" and record["base"]["kind"] == "scratch"
    run = load_run(out)
    assert not run.policy.training and run.step == 100
    assert run.window["action_horizon"] == 16 and "state" in run.stats
    from pvi_pipeline.cache import CacheLoader

    batch = next(iter(CacheLoader([demo_cache], aux=[], batch_size=4, seed=0)))
    actions = run.policy.sample(batch, steps=4)
    assert actions.shape == (4, 16, 14) and torch.isfinite(actions).all()
    text = run_status(out)
    assert "method base" in text and "step 100/100" in text and "checkpoints 100" in text


def test_sigkill_then_resume_equals_uninterrupted_run(demo_cache, tmp_path):
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    common = [
        "train",
        "--cache",
        str(demo_cache),
        "--method",
        "base",
        "--steps",
        "24",
        "--batch-size",
        "8",
        "--lr",
        "2e-3",
        "--checkpoint-every",
        "4",
        "--log-every",
        "1",
        "--seed",
        "3",
    ]
    full = subprocess.run(entry_cmd(*common, "--out", str(ref)), capture_output=True, text=True)
    assert full.returncode == 0, full.stderr[-2000:]

    kill_after = random.Random().randint(6, 18)
    args = [*common, "--out", str(cut)]
    proc = subprocess.Popen(entry_cmd(*args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        rows = read_metrics(cut)
        if rows and rows[-1]["step"] >= kill_after:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, (
        f"run ended before the kill: {proc.stderr.read().decode()[-2000:]}"
    )
    killed_at = last_checkpoint(cut / "checkpoints").step
    assert killed_at < 24

    # the same command without --resume is refused; with it, the run continues
    again = subprocess.run(entry_cmd(*args), capture_output=True, text=True)
    assert again.returncode == 2 and "--resume" in again.stderr
    done = subprocess.run(entry_cmd(*args, "--resume"), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]

    ref_curve = [r["loss"] for r in read_metrics(ref)]
    assert [r["step"] for r in read_metrics(cut)] == list(range(1, 25))
    assert [r["loss"] for r in read_metrics(cut)] == ref_curve  # bit-identical loss curve
    a, b = _weights(ref), _weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_sigterm_saves_checkpoint_and_exits_cleanly(demo_cache, tmp_path):
    out = tmp_path / "term"
    args = [
        "train",
        "--cache",
        str(demo_cache),
        "--method",
        "base",
        "--out",
        str(out),
        "--steps",
        "1000",
        "--batch-size",
        "4",
        "--checkpoint-every",
        "1000",
        "--log-every",
        "1",
    ]
    proc = subprocess.Popen(entry_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not read_metrics(out):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr[-2000:]
    assert "pre-empted" in stdout
    ck = last_checkpoint(out / "checkpoints")
    assert ck is not None and 1 <= ck.step < 1000


@pytest.mark.slow
def test_two_process_data_parallel_matches_one_process(demo_cache, tmp_path):
    common = [
        "--cache",
        str(demo_cache),
        "--method",
        "base",
        "--steps",
        "6",
        "--batch-size",
        "8",
        "--checkpoint-every",
        "6",
        "--log-every",
        "1",
        "--dropout",
        "0",
    ]
    one = subprocess.run(
        entry_cmd("train", *common, "--out", str(tmp_path / "one")), capture_output=True, text=True
    )
    assert one.returncode == 0, one.stderr[-2000:]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    two = subprocess.run(
        torchrun + [str(entry_cmd()[1]), "train", *common, "--out", str(tmp_path / "two")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert two.returncode == 0, two.stderr[-3000:]
    l1 = [r["loss"] for r in read_metrics(tmp_path / "one")]
    l2 = [r["loss"] for r in read_metrics(tmp_path / "two")]
    np.testing.assert_allclose(l2, l1, rtol=1e-4, atol=1e-5)
    a, b = _weights(tmp_path / "one"), _weights(tmp_path / "two")
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-4, atol=1e-5)


# ---- clear errors, before any work ----------------------------------------------------------


def test_aux_method_with_encoder_the_cache_lacks(demo_cache, tmp_path):
    base = tmp_path / "base"
    train(_cfg(demo_cache, base, steps=2, checkpoint_every=2), progress=False)
    out = tmp_path / "pvi"
    with pytest.raises(UserError, match=r"dinov2.*vjepa2"):
        train(_cfg(demo_cache, out, method="pvi", init=str(base), aux=["dinov2"]), progress=False)
    assert not out.exists()  # nothing written


def test_init_base_trained_on_another_vlm_is_refused(demo_cache, tmp_path):
    from pvi_pipeline.cache.synthetic import make_synthetic_store

    other = tmp_path / "other.zarr"
    make_synthetic_store(other, vlm=((8, 64), "float32"), aux={"vjepa2": ((12, 64), "float32")})
    base = tmp_path / "base_other"
    train(_cfg(other, base, steps=2, checkpoint_every=2), progress=False)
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
    with pytest.raises(UserError, match="--resume.*--overwrite"):
        train(_cfg(demo_cache, out), progress=False)
    with pytest.raises(UserError, match="exclusive"):
        train(_cfg(demo_cache, out), resume=True, overwrite=True, progress=False)
    with pytest.raises(ValueError, match="--init"):
        _cfg(demo_cache, out, method="pvi")
