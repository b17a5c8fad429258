"""`pvi-pipeline demos`: real MuJoCo experts into a LeRobot dataset; resume without duplicates."""

import fcntl
import json

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from pvi_pipeline.data.lerobot import LeRobotWriter, load_episode, open_dataset
from pvi_pipeline.errors import UserError
from pvi_pipeline.stages import demos

SIZE = "32x48"  # tiny images keep each 300-step episode to a few seconds


def _app():
    app = typer.Typer()
    app.command("demos")(demos.command)
    app.command("noop")(lambda: None)  # two commands, so "demos" stays a subcommand
    return app


def test_interrupted_run_resumes_without_duplicates(tmp_path, monkeypatch):
    out = tmp_path / "demos"
    args = [
        "demos",
        "--task",
        "transfer_cube",
        "--episodes",
        "3",
        "--out",
        str(out),
        "--seed",
        "1",
        "--image-size",
        SIZE,
    ]

    # Interrupt the first run right after its second episode is committed.
    real_add = LeRobotWriter.add_episode

    def add_then_die(self, *a, **kw):
        index = real_add(self, *a, **kw)
        if index == 1:
            raise KeyboardInterrupt
        return index

    monkeypatch.setattr(LeRobotWriter, "add_episode", add_then_die)
    result = CliRunner().invoke(_app(), args)
    assert result.exit_code != 0
    info = open_dataset(out)  # finalized on the way out: a valid 2-episode dataset
    assert info.episodes == [0, 1]
    first_state = load_episode(info, 0).state
    monkeypatch.setattr(LeRobotWriter, "add_episode", real_add)

    result = CliRunner().invoke(_app(), [*args, "--preview"])
    assert result.exit_code == 0, result.output
    info = open_dataset(out)
    assert info.episodes == [0, 1, 2]
    seeds = [info.seeds[e] for e in info.episodes]
    assert len(set(seeds)) == 3 and seeds == sorted(seeds) and all(s >= 100000 for s in seeds)
    assert info.tasks == {0: "pick up the red cube with the right arm and hand it over to the left arm"}
    ep = load_episode(info, 0)
    np.testing.assert_array_equal(ep.state, first_state)  # committed episodes are kept as they were
    assert len(ep) == 300 and ep.frames["cam_high"].shape == (300, 32, 48, 3) and len(ep.views) == 3
    # State at frame 0 is the start pose; actions move the arms.
    assert np.abs(np.diff(ep.action, axis=0)).sum() > 0

    cfg = json.loads((out / "demos_config.json").read_text())
    assert cfg["tasks"] == ["transfer_cube"] and cfg["seed"] == 1 and cfg["image_size"] == [32, 48]
    seeds_meta = json.loads((out / "meta/pvi_seeds.json").read_text())["episodes"]
    assert [r["sim_task"] for r in seeds_meta] == ["transfer_cube"] * 3
    assert sorted(p.name for p in (out / "preview").iterdir()) == sorted(
        [f"transfer_cube_episode_000000_{v}_{w}.png" for v in ep.views for w in ("first", "middle")]
        + ["transfer_cube_episode_000000.mp4"]
    )

    # A third run of the same command has nothing left to do, and needs no writer lock: it
    # passes while another worker holds it. Asking for more episodes then is refused clearly.
    with open(out / "meta" / "pvi_writer.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = CliRunner().invoke(_app(), args)
        assert result.exit_code == 0, result.output
        assert open_dataset(out).episodes == [0, 1, 2]
        more = [a if a != "3" else "4" for a in args]
        result = CliRunner().invoke(_app(), more)
        assert result.exit_code != 0
        assert "another LeRobotWriter" in result.output + str(result.exception)
    assert open_dataset(out).episodes == [0, 1, 2]


def test_bad_options_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="HxW"):
        demos.parse_image_size("240")
    with pytest.raises(UserError, match="even"):
        demos.parse_image_size("241x320")
    with pytest.raises(UserError, match="unknown task"):
        demos.resolve_tasks(["no_such_task"])
    assert demos.resolve_tasks(["all"])[0] == "transfer_cube"
    cfg = demos.DemosConfig(
        tasks=["transfer_cube"], episodes=1, out=str(tmp_path), seed=0, image_size=(32, 48)
    )
    (tmp_path / demos.CONFIG_FILE).write_text(cfg.model_copy(update={"seed": 5}).model_dump_json())
    with pytest.raises(UserError, match="seed"):
        demos.run(cfg)
