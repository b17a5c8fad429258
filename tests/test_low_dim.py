"""Low-dim mode (`observation.environment_state`, robomimic's `low_dim`): the object poses go
demos -> dataset -> cache -> train batch -> eval observation on a real tiny pipeline, and
datasets without them keep training vision-only."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _extract_fixtures import make_dataset  # noqa: E402

from pvi_pipeline.errors import UserError  # noqa: E402
from pvi_pipeline.schemas import keys  # noqa: E402
from pvi_pipeline.schemas.run import TrainConfig  # noqa: E402

TASK, SIZE, SEED = "press_button", (32, 48), 0
NAMES = ["button.x", "button.y", "button.depth"]


def _extract(dataset: Path, out: Path) -> Path:
    import torch

    from pvi_pipeline.cache.extraction import ExtractJob
    from pvi_pipeline.stages.extract import run

    threads = torch.get_num_threads()
    job = ExtractJob(
        datasets=[str(dataset)],
        out=str(out),
        encoders=["vjepa2-tiny"],
        vlm="vlm-tiny",
        frames=2,
        anchor_stride=4,
        torch_threads=1,
    )
    _, failed = run(job, progress=False)
    torch.set_num_threads(threads)  # extract sets its own count process-wide
    assert failed == 0
    return out


def _train(cache: Path, out: Path, **kw) -> Path:
    from pvi_pipeline.training.session import train

    cfg = dict(caches=[str(cache)], method="base", out=str(out), steps=2, batch_size=4)
    cfg |= dict(checkpoint_every=2, log_every=1, seed=0, torch_threads=1)
    train(TrainConfig(**(cfg | kw)), progress=False, device="cpu")
    return out


@pytest.fixture(scope="module")
def lowdim(tmp_path_factory):
    """Two press_button demos recorded by the demos stage, their cache, a --env-state base run."""
    from pvi_pipeline.stages import demos

    root = tmp_path_factory.mktemp("lowdim")
    cfg = demos.DemosConfig(tasks=[TASK], episodes=2, out=str(root / "ds"), seed=SEED, image_size=SIZE)
    dataset = demos.run(cfg)
    cache = _extract(dataset, root / "cache.zarr")
    run = _train(cache, root / "run-env", env_state=True)
    return dataset, cache, run


def test_demos_record_environment_state_with_names_and_stats(lowdim):
    from pvi_pipeline.data.lerobot import load_episode, open_dataset
    from pvi_pipeline.sim import make_env

    dataset, _, _ = lowdim
    info = json.loads((dataset / "meta/info.json").read_text())
    feat = info["features"][keys.OBS_ENV_STATE]
    assert feat == {"dtype": "float32", "shape": [3], "names": NAMES, "fps": 50}
    stats = json.loads((dataset / "meta/stats.json").read_text())
    opened = open_dataset(dataset)
    assert opened.env_state_dim == 3 and opened.env_state_names == NAMES
    episodes = [load_episode(opened, e) for e in opened.episodes]
    column = np.concatenate([ep.env_state for ep in episodes])
    assert column.dtype == np.float32 and column.shape == (opened.num_frames, 3)
    assert stats[keys.OBS_ENV_STATE]["min"] == column.astype(np.float64).min(0).tolist()
    assert stats[keys.OBS_ENV_STATE]["max"] == column.astype(np.float64).max(0).tolist()
    assert column[:, 2].max() > column[:, 2].min()  # the expert pressed the button: depth moved
    table = pq.read_table(next((dataset / "meta/episodes").glob("*/*.parquet")))
    assert f"stats/{keys.OBS_ENV_STATE}/max" in table.column_names
    # frame 0 is what the env shows right after reset with the episode's seed
    env = make_env(TASK, image_size=SIZE, render=False)
    first = env.reset(opened.seeds[0])["environment_state"]
    env.close()
    assert np.array_equal(episodes[0].env_state[0], first)


def test_cache_holds_the_dataset_column_and_its_stats(lowdim):
    from pvi_pipeline.cache import CacheStore
    from pvi_pipeline.data.lerobot import load_episode

    dataset, cache, _ = lowdim
    store = CacheStore.open(cache)
    assert store.env_state_dim == 3 and store.features["environment_state"] == ((3,), "float32")
    dataset_stats = json.loads((dataset / "meta/stats.json").read_text())[keys.OBS_ENV_STATE]
    for stat in ("min", "max"):
        assert store.stats["environment_state"][stat] == dataset_stats[stat]
    np.testing.assert_allclose(store.stats["environment_state"]["mean"], dataset_stats["mean"], rtol=1e-9)
    for unit in store.units():
        arrays = store.read_unit(unit.id, ["environment_state", "frame_index"])
        episode = load_episode(dataset, unit.episode_index)
        assert np.array_equal(arrays["environment_state"], episode.env_state[arrays["frame_index"]])


def test_train_batch_carries_it_normalized(lowdim):
    from pvi_pipeline.cache import CacheLoader, CacheStore
    from pvi_pipeline.data.stats import normalize

    _, cache, _ = lowdim
    store = CacheStore.open(cache)
    manifest = store.manifest().to_pylist()
    loader = CacheLoader([cache], aux=[], batch_size=4, seed=1, env_state=True)
    batch = next(loader)
    raw = np.stack(
        [
            store.read_unit(manifest[i]["unit"])["environment_state"][manifest[i]["sample"]]
            for _, i in loader.samples(0)
        ]
    )
    got = batch[keys.B_ENV_STATE]
    assert got.dtype.is_floating_point and tuple(got.shape) == (4, 3)
    assert np.array_equal(got.numpy(), normalize(raw, store.stats["environment_state"]))
    assert np.abs(got.numpy()).max() <= 1.0 + 1e-6
    loader.close()
    plain = CacheLoader([cache], aux=[], batch_size=4, seed=1)
    assert keys.B_ENV_STATE not in next(plain)  # only when asked for
    plain.close()


def test_env_state_run_records_it_and_eval_feeds_it(lowdim):
    from pvi_pipeline.data.stats import normalize
    from pvi_pipeline.evaluation.rollout import run_rollout
    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.sim import get_task, make_env
    from pvi_pipeline.training.run import read_record

    _, cache, run = lowdim
    record = read_record(run)
    assert record.train.env_state and record.head["env_state_dim"] == 3
    assert set(record.stats) == {"state", "action", "environment_state"}

    policy = RunPolicy.from_run(run, action_steps=4, sample_steps=2)
    assert policy.env_state_dim == 3
    env = make_env(TASK, image_size=SIZE, render=True)
    obs = env.reset(7)
    policy.reset(env, get_task(TASK), 7)
    batch = policy.batch(obs, policy.history.append(obs["images"]))
    want = normalize(obs["environment_state"][None], record.stats["environment_state"])
    assert np.array_equal(batch[keys.B_ENV_STATE].numpy(), want)

    result = run_rollout(env, policy, get_task(TASK), seed=7, max_steps=8)
    env.close()
    assert result.steps >= 1 and not result.aborted


def test_fine_tune_inherits_the_base_env_state(lowdim, tmp_path):
    from pvi_pipeline.training.run import load_run, read_record

    _, cache, base = lowdim
    tuned = _train(cache, tmp_path / "none", method="none", init=str(base), steps=1, checkpoint_every=1)
    record = read_record(tuned)
    assert not record.train.env_state and record.head["env_state_dim"] == 3
    assert "environment_state" in record.stats
    assert load_run(tuned).policy.head.cfg.env_state_dim == 3


def test_estimate_env_state_trains_on_it_and_eval_feeds_only_the_cameras(lowdim, tmp_path):
    from pvi_pipeline.evaluation.rollout import run_rollout
    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.sim import get_task, make_env
    from pvi_pipeline.training.metrics import read_metrics
    from pvi_pipeline.training.run import read_record

    _, cache, _ = lowdim
    run = _train(cache, tmp_path / "est", estimate_env_state=True)
    record = read_record(run)
    assert record.head["env_state_estimate"] == 3 and record.head["env_state_dim"] == 0
    assert set(record.stats) == {"state", "action"}  # eval reads no environment_state
    assert all(r["env_estimate_mse"] >= 0 and "flow_loss" in r for r in read_metrics(run))
    policy = RunPolicy.from_run(run, action_steps=4, sample_steps=2)
    assert policy.env_state_dim == 0
    env = make_env(TASK, image_size=SIZE, render=True)
    obs = env.reset(7)
    policy.reset(env, get_task(TASK), 7)
    assert keys.B_ENV_STATE not in policy.batch(obs, policy.history.append(obs["images"]))
    result = run_rollout(env, policy, get_task(TASK), seed=7, max_steps=8)
    env.close()
    assert result.steps >= 1 and not result.aborted
    # a fine-tune inherits the estimator and keeps training it against the cache
    tuned = _train(cache, tmp_path / "none", method="none", init=str(run), steps=1, checkpoint_every=1)
    assert read_record(tuned).head["env_state_estimate"] == 3 and "env_estimate_mse" in read_metrics(tuned)[0]
    with pytest.raises(ValueError, match="pick one"):
        TrainConfig(
            caches=[str(cache)],
            method="base",
            out=str(tmp_path / "x"),
            env_state=True,
            estimate_env_state=True,
        )


def test_flat_estimator_run_records_its_readout_and_needs_positions(lowdim, tmp_path):
    from pvi_pipeline.evaluation.runtime import RunPolicy
    from pvi_pipeline.models.action_head import FlatEnvStateEstimator
    from pvi_pipeline.training.run import read_record

    _, cache, _ = lowdim
    run = _train(
        cache,
        tmp_path / "flat",
        estimate_env_state=True,
        vl_positions=True,
        env_estimator="flat",
        steps=1,
        checkpoint_every=1,
    )
    head = read_record(run).head
    assert head["env_estimator"] == "flat" and head["env_state_estimate"] == 3 and head["vl_positions"] > 0
    estimator = RunPolicy.from_run(run, action_steps=4, sample_steps=2).policy.env_estimator
    assert isinstance(estimator, FlatEnvStateEstimator) and estimator.positions == head["vl_positions"]
    for flags in ({"estimate_env_state": True}, {"vl_positions": True}):
        with pytest.raises(ValueError, match="needs --estimate-env-state and --vl-positions"):
            TrainConfig(
                caches=[str(cache)], method="base", out=str(tmp_path / "x"), env_estimator="flat", **flags
            )


def test_dataset_without_env_state_trains_vision_only_and_env_state_is_refused(tmp_path):
    from pvi_pipeline.cache import CacheLoader, CacheStore
    from pvi_pipeline.data.lerobot import load_episode, open_dataset
    from pvi_pipeline.training.run import read_record

    dataset = make_dataset(tmp_path / "ds", episodes=2, length=8)  # the synthetic writer: no env state
    assert keys.OBS_ENV_STATE not in open_dataset(dataset).features
    assert load_episode(dataset, 0).env_state is None
    cache = _extract(dataset, tmp_path / "cache.zarr")
    store = CacheStore.open(cache)
    assert store.env_state_dim == 0 and "environment_state" not in store.features
    assert set(store.stats) == {"state", "action"}

    run = _train(cache, tmp_path / "run", steps=1, checkpoint_every=1)
    record = read_record(run)
    assert record.head["env_state_dim"] == 0 and set(record.stats) == {"state", "action"}

    with pytest.raises(UserError, match=rf"{cache}.*'environment_state'"):
        _train(cache, tmp_path / "run-env", env_state=True)
    assert not (tmp_path / "run-env").exists()  # refused before the run dir is made
    with pytest.raises(UserError, match=rf"{cache}: --estimate-env-state \(its training target\)"):
        _train(cache, tmp_path / "run-est", estimate_env_state=True)
    with pytest.raises(UserError, match="environment_state"):
        CacheLoader([cache], aux=[], batch_size=2, env_state=True)
    # a fine-tune cannot switch low-dim mode on: it reads what its base read
    with pytest.raises(UserError, match="trained without environment_state"):
        _train(cache, tmp_path / "ft", method="none", init=str(run), env_state=True)


def test_mixture_of_caches_with_different_env_state_widths_is_refused(tmp_path):
    from pvi_pipeline.cache import CacheLoader
    from pvi_pipeline.cache.synthetic import make_synthetic_store
    from pvi_pipeline.training.session import prepare

    a = make_synthetic_store(tmp_path / "a.zarr", num_episodes=2, env_state_dim=3)
    b = make_synthetic_store(tmp_path / "b.zarr", num_episodes=2, env_state_dim=5, identity="b")
    with pytest.raises(UserError, match=rf"{b.path}.*5 dims.*{a.path}.*3"):
        CacheLoader([a.path, b.path], aux=[], batch_size=2, env_state=True)
    cfg = TrainConfig(
        caches=[str(a.path), str(b.path)], method="base", out=str(tmp_path / "r"), env_state=True
    )
    with pytest.raises(UserError, match=rf"{b.path}.*5 dims.*{a.path}.*3"):
        prepare(cfg)
    # the same widths mix; each cache normalizes with its own stats
    c = make_synthetic_store(tmp_path / "c.zarr", num_episodes=2, env_state_dim=3, identity="c")
    loader = CacheLoader([a.path, c.path], aux=[], batch_size=4, env_state=True)
    assert tuple(next(loader)[keys.B_ENV_STATE].shape) == (4, 3)
    loader.close()


def test_train_cli_has_the_env_state_flag():
    import typer
    from typer.testing import CliRunner

    from pvi_pipeline.stages.train import command

    app = typer.Typer()
    app.command("train")(command)
    app.command("noop")(lambda: None)
    res = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0 and "--env-state" in res.output
    assert "low-dim mode: also condition on the cache's" in res.output.lower()
