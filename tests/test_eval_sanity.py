"""Sanity policies through the real eval path (MuJoCo sim): expert succeeds, zero/random do not;
a killed eval resumes to the same rollouts table; videos are written and marked."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pvi_pipeline.data.video import read_video
from pvi_pipeline.evaluation import rollouts as rio
from pvi_pipeline.evaluation.config import EvalConfig
from pvi_pipeline.evaluation.runner import run_eval
from pvi_pipeline.sim import rollout_expert

TASK = "transfer_cube"
SMALL = (48, 64)  # rendering cost is per pixel: tiny frames keep video tests fast


def _cfg(tmp_path, name, **kw):
    base = dict(
        out=str(tmp_path / name), tasks=[TASK], episodes=3, seed=0, videos=0, image_size=SMALL, progress=False
    )
    return EvalConfig(**(base | kw))


def _table_without_time(out):
    return rio.read_rollouts(out).drop_columns(["time_s"]).to_pylist()


def test_expert_gets_its_known_success_rate(tmp_path):
    result = run_eval(_cfg(tmp_path, "expert", policy="expert"))
    rows = result.table.to_pylist()
    assert [r["seed"] for r in rows] == [2**30 + i for i in range(3)]
    # The known rate: the same expert driven directly through the sim API, same seeds.
    direct = [rollout_expert(TASK, r["seed"])[1] for r in rows]
    assert sum(direct) >= 2, "the scripted expert should solve most layouts"
    assert [r["success"] for r in rows] == direct
    assert result.eval_info["overall"]["pc_success"] == pytest.approx(100.0 * sum(direct) / 3)
    assert all(r["steps"] < 400 for r in rows if r["success"])


@pytest.mark.parametrize("policy", ["zero", "random"])
def test_zero_and_random_policies_fail(tmp_path, policy):
    result = run_eval(_cfg(tmp_path, policy, policy=policy, episodes=2))
    rows = result.table.to_pylist()
    assert [r["success"] for r in rows] == [False, False]
    # They ran the whole episode (no early stop without success).
    from pvi_pipeline.sim import get_task

    assert all(r["steps"] == get_task(TASK).max_steps for r in rows)
    assert result.eval_info["overall"]["pc_success"] == 0.0


def test_video_is_written_with_views_side_by_side_caption_and_outcome_border(tmp_path):
    from pvi_pipeline.evaluation.rollout import CAPTION_HEIGHT

    result = run_eval(_cfg(tmp_path, "vid", policy="expert", episodes=1, videos=1, max_steps=20))
    row = result.table.to_pylist()[0]
    assert row["video"] and not row["success"]  # 20 steps is too short to hand the cube over
    video = read_video(result.out / row["video"])
    h, w = SMALL
    assert video.frames.shape == (row["steps"] + 1, h + CAPTION_HEIGHT + 8, 3 * w + 8, 3)
    corner = video.frames[:, 1, 1].astype(int).mean(axis=0)
    assert corner[0] > 150 and corner[1] < 100  # red border: failure
    # the caption strip under the views has text, and its step counter changes frame to frame
    strip = video.frames[:, 4 + h : 4 + h + CAPTION_HEIGHT, 4 : 4 + 3 * w].astype(int)
    assert (strip.max(axis=(1, 2, 3)) > 150).all()
    assert np.abs(strip[0] - strip[-1]).max() > 100
    assert result.eval_info["per_task"][0]["metrics"]["video_paths"] == [row["video"]]


def test_killed_eval_resumes_to_the_same_table(tmp_path):
    common = dict(policy="zero", episodes=4, max_steps=60)
    reference = run_eval(_cfg(tmp_path, "whole", **common))
    # A real kill: an eval process gets SIGKILL after its first committed rollout.
    out = tmp_path / "killed"
    code = (
        "from pvi_pipeline.evaluation.config import EvalConfig\n"
        "from pvi_pipeline.evaluation.runner import run_eval\n"
        "import time\n"
        "def slow(_): time.sleep(30)\n"  # park after the first rollout so the kill lands mid-eval
        f"run_eval(EvalConfig(out={str(out)!r}, tasks=[{TASK!r}], episodes=4, max_steps=60, seed=0, videos=0,"
        f" image_size={SMALL}, policy='zero', progress=False), on_record=slow)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=os.environ | {"MUJOCO_GL": "egl"})
    try:
        deadline = time.time() + 60
        while not rio.finished_rollouts(out) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    done = rio.finished_rollouts(out)
    assert 1 <= len(done) < 4, f"kill should land mid-eval, finished: {done}"
    assert not (out / rio.ROLLOUTS_FILE).exists()
    resumed = run_eval(_cfg(tmp_path, "killed", **common))
    assert resumed.ran == 4 - len(done)
    assert _table_without_time(resumed.out) == _table_without_time(reference.out)
    # Running it again is a no-op.
    assert run_eval(_cfg(tmp_path, "killed", **common)).ran == 0


def test_two_workers_give_the_same_table(tmp_path):
    one = run_eval(_cfg(tmp_path, "w1", policy="random", episodes=4, max_steps=40))
    two = run_eval(_cfg(tmp_path, "w2", policy="random", episodes=4, max_steps=40, workers=2))
    assert _table_without_time(one.out) == _table_without_time(two.out)
    assert np.isfinite(two.eval_info["overall"]["eval_s"])


def test_dask_scheduler_gives_the_same_table(tmp_path):
    from distributed import LocalCluster

    local = run_eval(_cfg(tmp_path, "local", policy="random", episodes=3, max_steps=30))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        dask = run_eval(
            _cfg(
                tmp_path,
                "dask",
                policy="random",
                episodes=3,
                max_steps=30,
                scheduler=cluster.scheduler_address,
            )
        )
    assert dask.ran == 3
    assert _table_without_time(local.out) == _table_without_time(dask.out)
