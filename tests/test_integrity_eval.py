"""Issue #31, the eval / serve / report side: nothing silently wrong.

Aborted rollouts are loud (console, eval_info.json, report, exit 1); a damaged weights file is
refused; `eval --server` executes chunks as in-process eval does (temporal ensembling included);
`serve` refuses non-finite and mis-sized inputs, browser origins and missing tokens, and names its
run without its folder; report files are written atomically; eval checks --device, --out and
--task before it writes anything, and its help quotes no results."""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import eval_pipeline_helpers as helpers  # noqa: E402

from pvi_pipeline import cli  # noqa: E402
from pvi_pipeline.errors import UserError  # noqa: E402
from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE  # noqa: E402
from pvi_pipeline.schemas.keys import VIEWS  # noqa: E402

TINY = ["--episodes", "1", "--max-steps", "2", "--videos", "0"]  # a rollout of two env steps


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A base run trained for 3 steps on one 30-frame expert demo (48x64 frames)."""
    root = tmp_path_factory.mktemp("integrity_eval")
    dataset = helpers.make_dataset(root, steps=30)
    cache = helpers.make_cache(dataset, root, anchor_stride=2)
    return helpers.make_run(cache, root, "base", steps=3)


@pytest.fixture(scope="module")
def server(tiny_run):
    """A policy server of the tiny run whose sessions execute 4-step chunks as predicted unless a
    reset asks otherwise (eval --server asks for its own chunk execution in every reset)."""
    from pvi_pipeline.serve.server import PolicyServer

    srv = PolicyServer.from_run(tiny_run, action_steps=4).start()
    yield srv
    srv.shutdown()


def _images(shape=(*helpers.IMAGE_SIZE, 3)):
    return {v: np.zeros(shape, np.uint8) for v in VIEWS}


def _serve_briefly(monkeypatch, seen: list, what=lambda server: server) -> None:
    """`serve` commands in this process start their server, note what(server) in `seen` and stop
    at once (as on Ctrl-C) instead of serving forever."""
    import threading

    from pvi_pipeline.serve.server import PolicyServer

    serve_forever = PolicyServer.serve_forever

    def briefly(self):
        seen.append(what(self))
        threading.Thread(target=self._server.shutdown).start()
        serve_forever(self)

    monkeypatch.setattr(PolicyServer, "serve_forever", briefly)


def _nan_actions(monkeypatch):
    """The zero sanity policy, diverged: every action it returns is NaN."""
    from pvi_pipeline.evaluation.policies import ZeroPolicy

    monkeypatch.setattr(ZeroPolicy, "act", lambda self, obs: np.full(14, np.nan, np.float32))


# --- 1: aborted rollouts are loud ---------------------------------------------------------------


def test_aborted_rollouts_are_reported_counted_and_exit_1(tmp_path, monkeypatch, capsys):
    from pvi_pipeline.evaluation.report import build_report

    _nan_actions(monkeypatch)
    out = tmp_path / "ev"
    args = ["eval", "--policy", "zero", "--task", "press_button", "--episodes", "2", "--max-steps", "3"]
    rc = cli.run([*args, "--videos", "0", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 1, captured.err
    assert "press_button: 0.0% [0-66] (0/2, 2 aborted)" in captured.out
    assert "aborted: 2 of 2 rollouts; first: press_button episode 0" in captured.out
    assert "step 0: non-finite action (14 of 14 values NaN/inf)" in captured.out
    last = captured.err.splitlines()[-1]  # after the progress bar: one line naming the failure
    assert last.startswith("failed: 2 of 2 rollouts aborted") and "Traceback" not in captured.err
    info = json.loads((out / "eval_info.json").read_text())  # written before the exit
    assert info["aborted"]["n"] == 2 and info["aborted"]["of"] == 2
    assert info["aborted"]["first"]["reason"] == "step 0: non-finite action (14 of 14 values NaN/inf)"
    assert info["per_task"][0]["metrics"]["n_aborted"] == 2 and info["overall"]["n_aborted"] == 2

    # The report marks the eval's column and cells and says why.
    report = build_report([out], tmp_path / "report").read_text()
    assert "| Task | ev (zero) ⚠ |" in report and "(0/2) ⚠ 2 aborted" in report
    assert "- ⚠ ev: 2 of 2 rollouts aborted on a non-finite action" in report
    assert json.loads((tmp_path / "report" / "report.json").read_text())["ev"]["aborted"] == 2

    # A healthy eval is not marked and exits 0.
    monkeypatch.undo()
    rc = cli.run([*args, "--videos", "0", "--out", str(tmp_path / "ok")])
    healthy = capsys.readouterr().out
    assert rc == 0 and "(0/2)" in healthy and "aborted:" not in healthy and "aborted)" not in healthy


def test_a_served_run_that_diverges_aborts_the_rollout_instead_of_sending_nan(
    tiny_run, server, tmp_path, monkeypatch, capsys
):
    """The server refuses to send a non-finite action (error code non_finite_action); eval
    --server aborts that rollout as in-process eval does, and exits 1."""
    from pvi_pipeline.evaluation.runtime import RunPolicy

    def diverged(self, obs, t, full=False):
        self.last_chunk = np.full((self.action_steps, 14), np.nan, np.float32)
        self.last_timing = {"encoders_s": 0.0, "vlm_s": 0.0, "action_head_s": 0.0, "plan_s": 0.0}
        return np.full((16 if full else self.action_steps, 14), np.nan, np.float32)

    monkeypatch.setattr(RunPolicy, "plan", diverged)
    rc = cli.run(
        ["eval", "--server", server.url, "--task", helpers.TASK, *TINY, "--out", str(tmp_path / "srv")]
    )
    assert rc == 1, capsys.readouterr().err
    info = json.loads((tmp_path / "srv" / "eval_info.json").read_text())
    assert info["aborted"]["n"] == 1
    assert "step 0: the server sent no action" in info["aborted"]["first"]["reason"]
    assert "is non-finite (14 of 14 values NaN/inf)" in info["aborted"]["first"]["reason"]


# --- 2: damaged weights are refused (needs the weights checksum of training/checkpoint.py) ------


def test_a_flipped_byte_in_the_weights_is_refused_by_eval_and_serve(tiny_run, tmp_path, monkeypatch, capsys):
    # Depends on Checkpoint.load_weights checking the sha256 recorded at save time (issue #31,
    # training side); it fails until that lands.
    from pvi_pipeline.training.checkpoint import require_checkpoint

    run = tmp_path / "run-flipped"
    shutil.copytree(tiny_run, run)
    weights = require_checkpoint(run).model_file
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0x01  # a tensor byte, not the header: safetensors still parses the file
    weights.write_bytes(bytes(data))

    rc = cli.run(["eval", "--run", str(run), *TINY, "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert rc == 2 and "model.safetensors" in err and "Traceback" not in err, err
    assert not (tmp_path / "ev" / "rollouts.parquet").exists()

    served = []
    _serve_briefly(monkeypatch, served)  # a server that loaded the weights stops at once
    rc = cli.run(["serve", "--run", str(run), "--port", "0"])
    err = capsys.readouterr().err
    assert rc == 2 and "model.safetensors" in err and "Traceback" not in err, err
    assert not served


# --- 7: eval --server executes chunks as in-process eval does -----------------------------------


def test_eval_through_the_server_ensembles_as_in_process_eval(tiny_run, server, tmp_path, monkeypatch):
    """Both evals on their defaults: the same chunk execution recorded, the same actions at every
    step (ACT ensembling of 4-step chunks on the server too), the same success counts."""
    import pyarrow.parquet as pq

    from pvi_pipeline.evaluation import rollout

    actions: dict[str, dict[int, list]] = {"local": {}, "srv": {}}
    run_rollout = rollout.run_rollout

    def recording(env, policy, task, seed, max_steps, record=False):
        act, steps = policy.act, actions[current].setdefault(seed, [])
        policy.act = lambda obs: steps.append(np.array(act(obs))) or steps[-1]
        try:
            return run_rollout(env, policy, task, seed, max_steps, record=record)
        finally:
            policy.act = act

    monkeypatch.setattr(rollout, "run_rollout", recording)
    common = ["--task", helpers.TASK, "--episodes", "2", "--seed", "4", "--max-steps", "10", "--videos", "0"]
    current = "local"
    assert cli.run(["eval", "--run", str(tiny_run), *common, "--out", str(tmp_path / "local")]) == 0
    current = "srv"
    assert cli.run(["eval", "--server", server.url, *common, "--out", str(tmp_path / "srv")]) == 0

    saved = {k: json.loads((tmp_path / k / "eval_config.json").read_text())["config"] for k in actions}
    for cfg in saved.values():
        assert (cfg["action_steps"], cfg["temporal_ensemble"]) == (4, 0.01)
    seeds = [EVAL_SEED_BASE + 4, EVAL_SEED_BASE + 5]
    assert sorted(actions["srv"]) == sorted(actions["local"]) == seeds
    for seed in seeds:
        assert len(actions["srv"][seed]) == len(actions["local"][seed]) > 0
        assert np.array_equal(np.stack(actions["srv"][seed]), np.stack(actions["local"][seed])), seed

    def rows(name):
        table = pq.read_table(tmp_path / name / "rollouts.parquet").to_pylist()
        return [{k: v for k, v in r.items() if k != "time_s"} for r in table]

    assert rows("srv") == rows("local")
    infos = {k: json.loads((tmp_path / k / "eval_info.json").read_text()) for k in actions}
    assert infos["srv"]["overall"]["n_success"] == infos["local"]["overall"]["n_success"]


def test_serve_options_set_the_sessions_chunk_execution(tiny_run, monkeypatch, capsys):
    started = []
    _serve_briefly(monkeypatch, started, lambda server: server.metadata)
    assert cli.run(["serve", "--run", str(tiny_run), "--port", "0"]) == 0
    assert cli.run(["serve", "--run", str(tiny_run), "--port", "0", "--temporal-ensemble", "off"]) == 0
    out = capsys.readouterr().out
    assert [(m["action_steps"], m["temporal_ensemble"]) for m in started] == [(4, 0.01), (8, "off")]
    assert "action_steps 4, temporal ensemble m=0.01;" in out


# --- 9: serve refuses what it cannot answer honestly, and who may not drive it -----------------


def test_serve_refuses_non_finite_inputs_and_outputs(server):
    from pvi_pipeline.serve.client import PolicyClient, ServerError

    with PolicyClient(server.url) as client:
        client.reset(seed=1, task=helpers.TASK)
        for value in (np.inf, np.nan):
            state = np.zeros(14, np.float32)
            state[3] = value
            with pytest.raises(
                ServerError, match=r"obs.state: non-finite values \(NaN/inf\) at indices \[3\]"
            ):
                client.act({"state": state, "images": _images()})
        # A finite state far outside training gives a NaN action: refused, never sent.
        with pytest.raises(ServerError, match="action at step 0 is non-finite") as err:
            client.act({"state": np.full(14, 1e30, np.float32), "images": _images()})
        assert err.value.code == "non_finite_action"
        with pytest.raises(ServerError, match="failed at an earlier step"):
            client.act({"state": np.zeros(14, np.float32), "images": _images()})
        client.reset(seed=1, task=helpers.TASK)  # a reset starts over
        reply = client.act({"state": np.zeros(14, np.float32), "images": _images()})
        assert np.isfinite(reply["action"]).all() and reply["chunk"].shape == (4, 14)


@pytest.mark.parametrize(
    ("message", "words"),
    [
        ({"fps": float("inf")}, "reset.fps: expected the control rate in Hz, a number in [1, 1000], got inf"),
        ({"fps": 0}, "reset.fps"),
        ({"fps": 1e9}, "reset.fps"),
        ({"temporal_ensemble": -1}, "reset.temporal_ensemble: expected a weight decay m >= 0"),
        ({"temporal_ensemble": "on"}, "reset.temporal_ensemble"),
    ],
)
def test_serve_refuses_bad_reset_numbers_by_name(server, message, words):
    from pvi_pipeline.serve.client import PolicyClient, ServerError

    with PolicyClient(server.url) as client:
        with pytest.raises(ServerError) as err:
            client.request({"type": "reset", "seed": 1, "instruction": "x", **message})
        assert words in str(err.value) and "internal error" not in str(err.value)


@pytest.mark.parametrize("shape", [(0, 0, 3), (96, 128, 3), (48, 0, 3)])
def test_serve_refuses_frames_of_another_size_and_names_the_size_it_takes(server, shape):
    from pvi_pipeline.serve.client import PolicyClient, ServerError

    with PolicyClient(server.url) as client:
        client.reset(seed=1, task=helpers.TASK)
        with pytest.raises(ServerError) as err:
            client.act({"state": np.zeros(14, np.float32), "images": _images(shape)})
        message = str(err.value)
        assert f"a {shape[0]}x{shape[1]} frame; this run takes 48x64 frames" in message, message
        assert "internal error" not in message


def test_serve_metadata_names_the_run_without_its_folder(tiny_run, server):
    from pvi_pipeline.serve.client import fetch_metadata

    meta = fetch_metadata(server.url)
    assert meta["run"] == tiny_run.name and "run_dir" not in meta
    text = json.dumps(meta)
    assert str(tiny_run.resolve()) not in text and str(tiny_run.parent) not in text


def test_serve_refuses_browser_origins_unless_allowed(server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    from pvi_pipeline.serve.server import PolicyServer

    with pytest.raises(InvalidStatus) as err:  # any web page open on the machine sends its Origin
        connect(server.url, origin="http://evil.example", open_timeout=5)
    assert err.value.response.status_code == 403
    assert b"--allow-origin http://evil.example" in err.value.response.body
    with connect(server.url, open_timeout=5):  # a robot client sends no Origin
        pass
    with PolicyServer(
        server.policy, server.metadata, allowed_origins=["http://localhost:3000"]
    ).start() as other:
        with connect(other.url, origin="http://localhost:3000", open_timeout=5):
            pass
        with pytest.raises(InvalidStatus):
            connect(other.url, origin="http://localhost:3001", open_timeout=5)


def test_serve_token_is_required_when_set(server, monkeypatch, tiny_run):
    from pvi_pipeline.serve.client import PolicyClient
    from pvi_pipeline.serve.server import PolicyServer

    monkeypatch.delenv("PVI_SERVE_TOKEN", raising=False)
    with PolicyServer(server.policy, server.metadata, token="s3cret").start() as guarded:
        with pytest.raises(UserError, match=r"refused the connection \(HTTP 401: missing or wrong token"):
            PolicyClient(guarded.url)
        with pytest.raises(UserError, match="HTTP 401"):
            PolicyClient(guarded.url, token="guess")
        with PolicyClient(guarded.url, token="s3cret") as client:
            assert client.reset(seed=1, task=helpers.TASK)["type"] == "reset"
        monkeypatch.setenv("PVI_SERVE_TOKEN", "s3cret")  # what `eval --server` clients send
        with PolicyClient(guarded.url) as client:
            assert client.metadata["run"] == tiny_run.name

    # `serve --token`, or the variable, reaches the server.
    tokens = []
    _serve_briefly(monkeypatch, tokens, lambda server: server.token)
    assert cli.run(["serve", "--run", str(tiny_run), "--port", "0", "--token", "flag"]) == 0
    assert cli.run(["serve", "--run", str(tiny_run), "--port", "0"]) == 0
    monkeypatch.delenv("PVI_SERVE_TOKEN")
    assert cli.run(["serve", "--run", str(tiny_run), "--port", "0"]) == 0
    assert tokens == ["flag", "s3cret", None]


# --- 15: report files are written atomically ---------------------------------------------------


def test_a_report_killed_while_plotting_leaves_the_previous_files(tmp_path, monkeypatch, capsys):
    from matplotlib.figure import Figure

    from pvi_pipeline.evaluation.report import build_report

    ev = tmp_path / "zero"
    args = ["eval", "--policy", "zero", "--task", "press_button", *TINY, "--out", str(ev)]
    assert cli.run(args) == 0
    report = tmp_path / "report"
    build_report([ev], report)
    before = {p.name: p.read_bytes() for p in report.iterdir()}
    assert before["success.png"].startswith(b"\x89PNG") and len(before["success.png"]) > 1000

    def killed_midway(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"\x89PNG\r\n")  # the first bytes, then the process dies
        raise RuntimeError("killed while writing")

    monkeypatch.setattr(Figure, "savefig", killed_midway)
    with pytest.raises(RuntimeError, match="killed while writing"):
        build_report([ev], report)
    assert {p.name: p.read_bytes() for p in report.iterdir()} == before  # no temp file either


# --- 12 / 18: eval checks its flags before writing, and its help -------------------------------


def test_eval_refuses_a_missing_cuda_before_writing(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "ev"
    rc = cli.run(
        ["eval", "--policy", "zero", "--task", "press_button", *TINY, "--device", "cuda", "--out", str(out)]
    )
    assert rc == 2 and "--device cuda: CUDA is not available" in capsys.readouterr().err
    assert not out.exists()  # no eval_config.json that would lock the folder to cuda
    assert cli.run(["eval", "--policy", "zero", "--task", "press_button", *TINY, "--out", str(out)]) == 0


def test_eval_task_defaults_to_the_runs_tasks_and_is_required_for_sanity_policies(
    tiny_run, server, tmp_path, capsys
):
    for name, policy in (("ev", ["--run", str(tiny_run)]), ("srv", ["--server", server.url])):
        out = tmp_path / name
        assert cli.run(["eval", *policy, *TINY, "--out", str(out)]) == 0
        assert json.loads((out / "eval_config.json").read_text())["config"]["tasks"] == [helpers.TASK]
    capsys.readouterr()
    assert cli.run(["eval", "--policy", "zero", *TINY, "--out", str(tmp_path / "zero")]) == 2
    err = capsys.readouterr().err
    assert "--task is required with --policy zero" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "zero").exists()


def test_a_folder_holding_another_eval_names_overwrite(tmp_path, capsys):
    out = tmp_path / "ev"
    base = ["eval", "--policy", "zero", "--task", "press_button", *TINY, "--out", str(out)]
    assert cli.run(base) == 0
    capsys.readouterr()
    assert cli.run([*base, "--seed", "1"]) == 2
    err = capsys.readouterr().err
    assert "holds a different eval (seed: 0 -> 1)" in err and "--overwrite" in err
    assert cli.run([*base, "--seed", "1", "--overwrite"]) == 0


def test_eval_out_that_is_a_file_or_read_only_is_one_line(tmp_path, monkeypatch, capsys):
    import os

    afile = tmp_path / "afile"
    afile.write_text("x")
    args = ["eval", "--policy", "zero", "--task", "press_button", *TINY, "--out"]
    assert cli.run([*args, str(afile)]) == 2
    err = capsys.readouterr().err
    assert f"--out {afile}: is a file, not a folder" in err and len(err.splitlines()) == 1
    assert afile.read_text() == "x"

    readonly = tmp_path / "ro"
    readonly.mkdir()
    access = os.access  # root may write anywhere: make this folder read-only for the check

    def read_only(path, mode, **kw):
        return access(path, mode, **kw) and not (str(path) == str(readonly) and mode & os.W_OK)

    monkeypatch.setattr(os, "access", read_only)
    assert cli.run([*args, str(readonly)]) == 2
    err = capsys.readouterr().err
    assert f"--out {readonly}: {readonly} is not writable" in err and len(err.splitlines()) == 1
    assert list(readonly.iterdir()) == []


@pytest.mark.parametrize("stage", ["eval", "serve"])
def test_help_fits_100_columns_groups_options_and_quotes_no_results(stage, capsys):
    import importlib
    import inspect

    assert cli.run([stage, "--help"]) == 0
    text = capsys.readouterr().out
    assert text and max(len(line) for line in text.splitlines()) <= 100
    assert not re.search(r"\d+ -> \d+|\d+/\d+", text), text  # no "43 -> 48/50"
    command = importlib.import_module(f"pvi_pipeline.stages.{stage}").command
    panels = {p.default.rich_help_panel for p in inspect.signature(command).parameters.values()}
    assert None not in panels and len(panels) >= 3, panels
