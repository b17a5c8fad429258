"""The policy runtime on real trained runs (tiny preset): chunked re-planning, determinism,
unseen-task labelling, demo-seed checks, and a report with parameters and loss curves."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import eval_pipeline_helpers as helpers  # noqa: E402

from pvi_pipeline.errors import UserError  # noqa: E402
from pvi_pipeline.evaluation.config import EvalConfig  # noqa: E402
from pvi_pipeline.evaluation.report import build_report  # noqa: E402
from pvi_pipeline.evaluation.runner import run_eval  # noqa: E402
from pvi_pipeline.evaluation.runtime import RunPolicy  # noqa: E402
from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE  # noqa: E402

# The demo is recorded with a seed inside the eval range on purpose, to test the overlap check.
DEMO_SEED = EVAL_SEED_BASE + 1


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runtime")
    dataset = helpers.make_dataset(root, steps=30, seed=DEMO_SEED)
    cache = helpers.make_cache(dataset, root, anchor_stride=2)
    base = helpers.make_run(cache, root, "base", steps=3)
    pvi = helpers.make_run(cache, root, "pvi", init=base, steps=3, aux=["vjepa2"])
    return root, base, pvi


def _rollout_actions(policy, seed, steps=20):
    from pvi_pipeline.sim import get_task, make_env

    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    obs = env.reset(seed)
    policy.reset(env, get_task(helpers.TASK), seed)
    actions = []
    for _ in range(steps):
        actions.append(policy.act(obs))
        obs = env.step(actions[-1])
    env.close()
    return np.stack(actions)


def test_a_run_on_a_quantized_cache_is_fed_quantized_features_in_eval(runs):
    """Training read int8 codes x scales; eval encodes online, so it must quantize the same way
    (recorded in the run's config) or the policy sees other features than it was trained on."""
    import torch

    from pvi_pipeline.cache.quantize import roundtrip
    from pvi_pipeline.evaluation.runtime import online_features
    from pvi_pipeline.sim import get_task, make_env

    root, _, _ = runs
    dataset = next(p for p in root.iterdir() if (p / "meta" / "info.json").exists())
    cache = helpers.make_cache(dataset, root, anchor_stride=2, name="q", storage="int8")
    base = helpers.make_run(cache, root, "base", steps=2, name="q-base")
    pvi = helpers.make_run(cache, root, "pvi", init=base, steps=2, aux=["vjepa2"], name="q-pvi")
    assert json.loads((pvi / "config.json").read_text())["storage"] == {"vjepa2": "int8", "vl_embs": "int8"}
    policy = RunPolicy.from_run(pvi, action_steps=8, sample_steps=2)
    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    obs = env.reset(EVAL_SEED_BASE + 3)
    policy.reset(env, get_task(helpers.TASK), EVAL_SEED_BASE + 3)
    policy.history.append(obs["images"])
    batch = policy.batch(obs, 0)
    raw = online_features(policy.history, 0, policy.encoders, policy.vlm, policy.window, obs["instruction"])
    env.close()
    for got, online in ((batch["aux"]["vjepa2"], raw["vjepa2"]), (batch["vl_embs"], raw["vl_embs"])):
        assert torch.equal(got, roundtrip(online, "int8")) and not torch.equal(got, online)


def test_runtime_replans_every_action_steps_and_is_seeded(runs):
    _, _, pvi = runs
    policy = RunPolicy.from_run(pvi, action_steps=8, sample_steps=4)
    assert [e.name for e in policy.encoders] == ["vjepa2"] and policy.vlm is not None
    a = _rollout_actions(policy, seed=EVAL_SEED_BASE + 7)
    assert len(policy.plan_s) == 3  # steps 0, 8, 16 of 20
    assert a.shape == (20, 14) and a.dtype == np.float32 and np.isfinite(a).all()
    # The first 8 actions are the first 8 of one sampled chunk, unnormalized with the run's stats.
    import torch

    from pvi_pipeline.data.stats import unnormalize
    from pvi_pipeline.sim import get_task, make_env

    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    obs = env.reset(EVAL_SEED_BASE + 7)
    policy.reset(env, get_task(helpers.TASK), EVAL_SEED_BASE + 7)
    policy.history.append(obs["images"])
    gen = torch.Generator().manual_seed(EVAL_SEED_BASE + 7)
    chunk = policy.policy.sample(policy.batch(obs, 0), steps=4, generator=gen)[0].numpy()  # [16, 14]
    stats = json.loads((pvi / "config.json").read_text())["stats"]["action"]
    np.testing.assert_allclose(a[:8], unnormalize(chunk, stats)[:8], rtol=1e-6, atol=1e-6)
    env.close()
    # The sampler is seeded by the rollout seed: same seed -> same actions, other seed -> other.
    assert np.array_equal(a, _rollout_actions(policy, seed=EVAL_SEED_BASE + 7))
    assert not np.array_equal(a, _rollout_actions(policy, seed=EVAL_SEED_BASE + 8))
    every_step = RunPolicy.from_run(pvi, action_steps=1, sample_steps=4)
    _rollout_actions(every_step, seed=EVAL_SEED_BASE + 7, steps=5)
    assert len(every_step.plan_s) == 5
    with pytest.raises(UserError, match="action horizon"):
        RunPolicy.from_run(pvi, action_steps=17)


def test_eval_of_unseen_task_is_allowed_and_labelled_and_report_builds(runs, tmp_path):
    root, base, pvi = runs
    evals = []
    for run in (base, pvi):
        cfg = EvalConfig(
            out=str(tmp_path / run.name),
            run=str(run),
            tasks=["transfer_cube", "insertion"],
            episodes=1,
            seed=10,
            max_steps=12,
            videos=1,
            progress=False,
        )
        result = run_eval(cfg)
        rows = {r["task"]: r for r in result.table.to_pylist()}
        assert rows["transfer_cube"]["in_training_tasks"] is True
        assert rows["insertion"]["in_training_tasks"] is False
        assert result.eval_info["labels"]["insertion"] == "insertion (unseen)"
        assert rows["insertion"]["steps"] == 12 and rows["insertion"]["video"]
        saved = json.loads((tmp_path / run.name / "eval_config.json").read_text())
        assert saved["image_size"] == list(helpers.IMAGE_SIZE)  # the training dataset's frames
        assert saved["method"] == json.loads((run / "config.json").read_text())["train"]["method"]
        evals.append(result.out)

    report = build_report(evals, tmp_path / "report", baseline="run-base")
    text = report.read_text()
    assert "| Task | run-base (base) | run-pvi (pvi) |" in text
    assert "`insertion` |" in text and "(0/1) †" in text
    assert "Δ vs. run-base (pp)" in text
    # Parameter breakdown in the paper's rows: PVI trains a plug-in branch, its main DiT is frozen.
    lines = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("|")}
    assert "Plug-in branch" in lines and "Main DiT" in lines
    pvi_branch = lines["Plug-in branch"].split("|")[3]
    assert not pvi_branch.strip().startswith("0 ")
    assert (tmp_path / "report" / "loss.png").stat().st_size > 1000
    assert "![loss curves](loss.png)" in text


def test_rollout_seeds_never_reuse_a_training_demo_seed(runs, tmp_path):
    _, _, pvi = runs
    # --seed 0: rollout seeds 2**30, 2**30 + 1, ... and the demo used 2**30 + 1.
    with pytest.raises(UserError, match="training demos"):
        run_eval(
            EvalConfig(
                out=str(tmp_path / "clash"),
                run=str(pvi),
                tasks=["transfer_cube"],
                episodes=2,
                seed=0,
                progress=False,
            )
        )
    assert not (tmp_path / "clash" / "rollouts.parquet").exists()


@pytest.mark.parametrize(
    "run_name, action_steps, most", [("pvi", 5, 0.5), ("pvi", 8, 1.0), ("base", 8, 0.15)]
)
def test_rendering_only_the_frames_windows_use_gives_the_same_rollout(runs, run_name, action_steps, most):
    """run_rollout renders a step only if the policy's windows will read it: the actions must
    equal those of a rollout that renders every frame."""
    from pvi_pipeline.evaluation.rollout import run_rollout
    from pvi_pipeline.sim import get_task, make_env

    _, base, pvi = runs
    seed = EVAL_SEED_BASE + 3
    run = {"pvi": pvi, "base": base}[run_name]  # V-JEPA2 windows + VLM / the VLM only
    policy = RunPolicy.from_run(run, action_steps=action_steps, sample_steps=2)
    every_frame = _rollout_actions(policy, seed=seed, steps=40)
    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    rendered, actions = [], []
    step, act = env.step, policy.act
    env.step = lambda a, render=True: rendered.append(render) or step(a, render)
    policy.act = lambda obs: actions.append(act(obs)) or actions[-1]
    result = run_rollout(env, policy, get_task(helpers.TASK), seed, max_steps=40)
    env.close()
    assert result.steps == 40 and np.array_equal(np.stack(actions), every_frame)
    assert 0 < sum(rendered) <= most * len(rendered), sum(rendered)


def test_a_resumed_eval_never_mixes_weights(runs, tmp_path):
    """eval_config.json records the checkpoint step and weights hash; once the run has trained on,
    resuming the folder is refused (rollouts of two models would be mixed) until --overwrite
    starts over from the new weights. A second eval on the folder is refused while one holds it;
    its files are readable by the team (not mkstemp's 0600)."""
    import stat

    from pvi_pipeline.leases import OwnerLock
    from pvi_pipeline.schemas.run import TrainConfig
    from pvi_pipeline.training.session import train

    root, base, _ = runs
    cache = json.loads((base / "config.json").read_text())["caches"][0]["path"]
    run = tmp_path / "run"
    tcfg = TrainConfig(caches=[cache], method="base", out=str(run), steps=4, batch_size=4,
                       checkpoint_every=2, log_every=1, seed=0)  # fmt: skip
    train(tcfg, stop_after=2, progress=False, device="cpu")
    cfg = EvalConfig(out=str(tmp_path / "ev"), run=str(run), tasks=[helpers.TASK], episodes=2, seed=3,
                     max_steps=8, videos=1, progress=False)  # fmt: skip
    run_eval(cfg)
    saved = json.loads((tmp_path / "ev" / "eval_config.json").read_text())["checkpoint"]
    assert saved["step"] == 2 and len(saved["weights_sha256"]) == 16
    written = [p for p in (tmp_path / "ev").rglob("*") if p.is_file()]
    assert written and all(stat.S_IMODE(p.stat().st_mode) & 0o044 for p in written)

    with OwnerLock(tmp_path / "ev", "eval"), pytest.raises(UserError, match="another eval is writing"):
        run_eval(cfg)

    train(tcfg, resume=True, progress=False, device="cpu")  # the run trains on to step 4
    more = cfg.model_copy(update={"episodes": 3})
    with pytest.raises(UserError, match="step 2 .* now holds step 4 .* --overwrite"):
        run_eval(more)
    result = run_eval(more, overwrite=True)
    assert result.ran == 3  # nothing kept from the step-2 weights
    assert json.loads((tmp_path / "ev" / "eval_config.json").read_text())["checkpoint"]["step"] == 4


def test_temporal_ensemble_averages_the_overlapping_chunks_oldest_first(runs):
    from pvi_pipeline.sim import get_task, make_env

    _, base, _ = runs
    policy = RunPolicy.from_run(base, action_steps=4, sample_steps=2, ensemble=0.5)
    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    obs = env.reset(EVAL_SEED_BASE + 3)
    policy.reset(env, get_task(helpers.TASK), EVAL_SEED_BASE + 3)
    for _ in range(6):
        action = policy.act(obs)
        obs = env.step(action)
    env.close()
    assert len(policy.plan_s) == 2  # chunks planned at steps 0 and 4, both still cover step 5
    (t0, c0), (t4, c4) = policy.chunks
    assert (t0, t4) == (0, 4) and c0.shape == (16, 14)
    w = np.exp(-0.5 * np.arange(2))  # the oldest chunk weighs most (ACT)
    np.testing.assert_allclose(action, (w[0] * c0[5] + w[1] * c4[1]) / w.sum(), rtol=1e-6, atol=1e-6)
    assert not np.allclose(action, c4[1])  # it is not just the newest chunk's action
    with pytest.raises(UserError, match=">= 0"):
        RunPolicy.from_run(base, action_steps=4, ensemble=-1.0)


@pytest.mark.parametrize("flags,expected", [([], (4, 0.01)), (["--temporal-ensemble", "off"], (8, None))])
def test_eval_cli_ensembles_a_run_by_default(runs, tmp_path, flags, expected):
    from typer.testing import CliRunner

    from pvi_pipeline.cli import app

    _, base, _ = runs
    out = tmp_path / "ev"
    args = ["eval", "--run", str(base), "--task", "transfer_cube", "--episodes", "1", "--seed", "10",
            "--max-steps", "6", "--videos", "0", "--out", str(out), *flags]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    saved = json.loads((out / "eval_config.json").read_text())["config"]
    assert (saved["action_steps"], saved["temporal_ensemble"]) == expected
