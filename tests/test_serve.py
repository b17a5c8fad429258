"""`pvi-pipeline serve` on a real tiny PVI run: a websocket server on 127.0.0.1 driven by the
client through whole MuJoCo rollouts and evals (bitwise parity with in-process eval), bad
requests, concurrent sessions, timeouts, and clean shutdown (also of the CLI process)."""

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import eval_pipeline_helpers as helpers  # noqa: E402

from pvi_pipeline.errors import UserError  # noqa: E402
from pvi_pipeline.evaluation.seeds import EVAL_SEED_BASE  # noqa: E402
from pvi_pipeline.schemas.keys import VIEWS  # noqa: E402
from pvi_pipeline.serve.client import PolicyClient, RemotePolicy, ServerError, fetch_metadata  # noqa: E402
from pvi_pipeline.serve.server import PolicyServer  # noqa: E402
from pvi_pipeline.serve.wire import pack, unpack  # noqa: E402

ACTION_STEPS = 5  # plan steps 12.5 apart line up with few plan steps: some frames are not wanted


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(pvi run, base run, a running server of the pvi run, an in-process RunPolicy of it)."""
    root = tmp_path_factory.mktemp("serve")
    dataset = helpers.make_dataset(root, steps=30)
    cache = helpers.make_cache(dataset, root, anchor_stride=2)
    base = helpers.make_run(cache, root, "base", steps=3)
    pvi = helpers.make_run(cache, root, "pvi", init=base, steps=3, aux=["vjepa2"])
    server = PolicyServer.from_run(pvi, action_steps=ACTION_STEPS).start()
    # In-process: the eval test compares with a RunPolicy loaded apart; here a session of the same
    # loaded model saves a load, and shares nothing with the server's sessions but the weights.
    local = server.policy.session()
    yield pvi, base, server, local
    server.shutdown()


def _rollout(policy, seed, max_steps=30, record=False):
    """run_rollout with the actions and the render flag of every step recorded."""
    from pvi_pipeline.evaluation.rollout import run_rollout
    from pvi_pipeline.sim import get_task, make_env

    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    actions, rendered = [], []
    step, act = env.step, policy.act
    env.step = lambda a, render=True: rendered.append(render) or step(a, render)
    policy.act = lambda obs: actions.append(act(obs)) or actions[-1]
    try:
        result = run_rollout(env, policy, get_task(helpers.TASK), seed, max_steps=max_steps, record=record)
    finally:
        policy.act = act
        env.close()
    return np.stack(actions), rendered, result


def test_metadata_describes_the_served_run(served):
    pvi, _, server, _ = served
    meta = fetch_metadata(server.url)
    assert meta["run"] == "run-pvi" and "run_dir" not in meta and meta["method"] == "pvi"
    assert meta["views"] == list(VIEWS) and meta["image_size"] == list(helpers.IMAGE_SIZE)
    assert meta["action_steps"] == ACTION_STEPS and meta["action_horizon"] == 16
    assert meta["encoders"] == ["vjepa2"] and meta["vlm"] is True and meta["env_state_dim"] == 0
    assert meta["state_dim"] == meta["action_dim"] == 14 and meta["fps"] == 50.0
    assert meta["demo_seeds"] == [helpers.DEMO_SEED]


def test_rollouts_through_the_server_equal_in_process_rollouts_bitwise(served):
    _, _, server, local = served
    remote = RemotePolicy(server.url, action_steps=ACTION_STEPS, record_timing=True)  # one session
    plans = len(local.plan_s)
    for seed, record in ((EVAL_SEED_BASE + 5, False), (EVAL_SEED_BASE + 6, True)):
        want, want_rendered, want_result = _rollout(local, seed, record=record)
        got, got_rendered, got_result = _rollout(remote, seed, record=record)
        assert np.array_equal(got, want) and got.dtype == np.float32
        assert got_rendered == want_rendered  # the server's wants_frame is the runtime's
        assert (got_result.success, got_result.steps) == (want_result.success, want_result.steps)
        if not record:
            assert 0 < sum(got_rendered) < len(got_rendered)  # frames no window reads were skipped
    assert sum(planned for _, _, planned in remote.timings) == len(local.plan_s) - plans == 2 * 6


def test_eval_through_the_server_matches_in_process_eval(served, tmp_path):
    from typer.testing import CliRunner

    from pvi_pipeline.cli import app
    from pvi_pipeline.evaluation.config import EvalConfig
    from pvi_pipeline.evaluation.runner import run_eval

    pvi, base, server, _ = served
    options = dict(
        tasks=["transfer_cube"], episodes=2, seed=10, max_steps=15, videos=1, action_steps=ACTION_STEPS
    )
    local = run_eval(
        EvalConfig(out=str(tmp_path / "local"), run=str(pvi.resolve()), progress=False, **options)
    )
    args = ["eval", "--server", server.url, "--task", "transfer_cube", "--episodes", "2", "--seed", "10"]
    args += [
        "--max-steps",
        "15",
        "--videos",
        "1",
        "--action-steps",
        str(ACTION_STEPS),
        "--temporal-ensemble",  # chunks as predicted, as the in-process config above
        "off",
        "--out",
        str(tmp_path / "srv"),
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "overall:" in res.output

    def rows(out):
        import pyarrow.parquet as pq

        return [
            {k: v for k, v in r.items() if k != "time_s"}
            for r in pq.read_table(out / "rollouts.parquet").to_pylist()
        ]

    assert rows(tmp_path / "srv") == rows(local.out) and len(rows(local.out)) == 2
    info = {name: json.loads((tmp_path / name / "eval_info.json").read_text()) for name in ("local", "srv")}
    assert info["srv"]["per_task"] == info["local"]["per_task"]
    assert info["srv"]["per_episode"] == info["local"]["per_episode"]
    assert (tmp_path / "srv" / info["srv"]["per_task"][0]["metrics"]["video_paths"][0]).stat().st_size > 0
    saved = {
        name: json.loads((tmp_path / name / "eval_config.json").read_text()) for name in ("local", "srv")
    }
    # The served run is known by its name (the server does not tell its folder), so the report
    # reads no parameters or loss of it.
    assert saved["srv"]["config"]["server"] == server.url and saved["srv"]["config"]["run"] == "run-pvi"
    assert saved["srv"].pop("run") is None and saved["local"].pop("run") == str(pvi.resolve())
    for s in saved.values():
        for key in ("out", "server", "progress", "run"):  # progress: the CLI's bar, off in run_eval above
            s["config"].pop(key)
    assert saved["srv"] == saved["local"]  # label, method, training tasks, image size, seeds checked

    # A server that serves another run than --run names is refused before any rollout.
    wrong = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "wrong"), "--run", str(base)])
    assert wrong.exit_code != 0 and "serves run" in str(wrong.exception)
    assert not (tmp_path / "wrong" / "rollouts.parquet").exists()


def _frame(shape=(*helpers.IMAGE_SIZE, 3), dtype=np.uint8):
    return np.zeros(shape, dtype=dtype)


def _images(**override):
    return {**{v: _frame() for v in VIEWS}, **override}


STATE = np.zeros(14, dtype=np.float32)
# (request, the words the error reply must contain); each is sent in a reset session at step 0.
BAD_ACTS = [
    (
        {"type": "act", "obs": {"images": _images()}},
        "obs.state: expected a float32 array of shape [14], got a NoneType",
    ),
    ({"type": "act", "obs": {"state": STATE.astype(np.float64), "images": _images()}}, "got a float64 array"),
    ({"type": "act", "obs": {"state": STATE[:13], "images": _images()}}, "of shape [13]"),
    ({"type": "act", "obs": {"state": STATE, "images": _images(), "foo": 1}}, "unknown key(s) ['foo']"),
    (
        {
            "type": "act",
            "obs": {"state": STATE, "images": _images(), "environment_state": np.zeros(7, np.float32)},
        },
        "trained without environment_state",
    ),
    ({"type": "act", "obs": {"state": STATE}}, "obs.images: step 0 needs its frame"),
    (
        {
            "type": "act",
            "obs": {"state": STATE, "images": {"cam_high": _frame(), "cam_left_wrist": _frame()}},
        },
        "the run's 3 cameras",
    ),
    (
        {"type": "act", "obs": {"state": STATE, "images": _images(cam_high=_frame(dtype=np.float32))}},
        "obs.images.cam_high",
    ),
    (
        {"type": "act", "obs": {"state": STATE, "images": _images(cam_high=_frame((48, 64, 4)))}},
        "uint8 array [H, W, 3]",
    ),
    (
        {"type": "act", "obs": {"state": STATE, "images": _images(cam_right_wrist=_frame((48, 60, 3)))}},
        "a 48x60 frame; this run takes 48x64 frames",
    ),
    ({"type": "act", "obs": [1, 2]}, "act.obs: expected a map"),
    ({"type": "act", "obs": {"state": STATE}, "extra": 1}, "act: unknown key(s) ['extra']"),
    ({"type": "fly"}, "message type 'fly'"),
    ({"type": "reset", "instruction": "x"}, "reset.seed: expected an integer"),
    ({"type": "reset", "seed": "7", "instruction": "x"}, "reset.seed"),
    ({"type": "reset", "seed": 7}, "give instruction"),
    ({"type": "reset", "seed": 7, "task": "no_such_task"}, "unknown sim task 'no_such_task'"),
    ({"type": "reset", "seed": 7, "instruction": "x", "action_steps": 17}, "between 1 and the horizon 16"),
    ({"type": "reset", "seed": 7, "instruction": "x", "fps": -1}, "reset.fps"),
    ({"type": "reset", "seed": 7, "instruction": "x", "cameras": 3}, "reset: unknown key(s) ['cameras']"),
]
BAD_FRAMES = [
    ("hello", "text frame"),
    (b"\xc1", "undecodable msgpack"),
    (pack([1, 2]), 'map with a string "type" key'),
    (
        pack(
            {
                "type": "act",
                "obs": {"state": {"__ndarray__": True, "data": b"123", "dtype": "<f4", "shape": [14]}},
            }
        ),
        "needs 56 bytes, got 3",
    ),
    (
        pack(
            {"type": "act", "obs": {"state": {"__ndarray__": True, "data": b"", "dtype": "O", "shape": [0]}}}
        ),
        "object arrays",
    ),
]


def test_bad_requests_get_named_errors_and_leave_the_session_where_it_was(served):
    _, _, server, local = served
    from pvi_pipeline.sim import make_env

    seed = EVAL_SEED_BASE + 9
    with PolicyClient(server.url) as client:
        with pytest.raises(ServerError, match="act before reset"):
            client.act({"state": STATE, "images": _images()})
        assert client.reset(seed=seed, task=helpers.TASK)["wants_frame"] is True
        for message, words in BAD_ACTS:
            with pytest.raises(ServerError) as err:
                client.request(message)
            assert words in str(err.value), (message, str(err.value))
        for frame, words in BAD_FRAMES:
            client._ws.send(frame)
            reply = unpack(client._ws.recv(timeout=10))
            assert reply["type"] == "error" and words in reply["message"], reply
        # After all that, the episode is still at step 0: the first action equals in-process eval's.
        env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
        obs = env.reset(seed)
        env.close()
        local.reset(env, None, seed)
        reply = client.act({"state": obs["state"], "images": obs["images"]})
        assert reply["t"] == 0 and reply["planned"] and np.array_equal(reply["action"], local.act(obs))
        assert reply["chunk"].shape == (ACTION_STEPS, 14) and np.array_equal(
            reply["chunk"][0], reply["action"]
        )
        assert set(reply["timing"]) == {"decode_s", "encoders_s", "vlm_s", "action_head_s", "server_s"}
    assert fetch_metadata(server.url)["run"] == "run-pvi"  # the server is still up


def test_wire_round_trips_arrays_and_refuses_what_it_cannot_carry():
    arrays = [
        np.arange(6, dtype=np.float32).reshape(2, 3),
        np.arange(4, dtype=">i8"),  # the byte order travels in the dtype string
        np.zeros((0, 3), np.uint8),
        np.ones((2, 2), bool)[:, :1],  # not C-contiguous
    ]
    message = unpack(
        pack({"type": "x", "arrays": arrays, "scalar": np.float32(2.5), "nested": {"a": [1, "b"]}})
    )
    for got, want in zip(message["arrays"], arrays, strict=True):
        assert got.dtype == want.dtype and np.array_equal(got, want)
    assert message["scalar"] == 2.5 and isinstance(message["scalar"], np.float32)
    assert message["nested"] == {"a": [1, "b"]}
    with pytest.raises(TypeError, match="object dtype"):
        pack({"type": "x", "a": np.array([None])})


def test_low_dim_sessions_need_the_environment_state(served):
    """A run trained with object poses (env_state_dim > 0) refuses observations without them."""
    from pvi_pipeline.serve.session import RequestError, Session

    _, _, server, _ = served
    session = Session(server.policy, {**server.metadata, "env_state_dim": 7}, threading.Lock())
    session.reset({"type": "reset", "seed": 1, "instruction": "press the button"})
    obs = {"state": STATE, "images": _images()}
    with pytest.raises(RequestError, match=r"obs.environment_state: expected a float32 array of shape \[7\]"):
        session.check_obs(obs)
    with pytest.raises(RequestError, match=r"shape \[7\], got a float32 array of shape \[6\]"):
        session.check_obs({**obs, "environment_state": np.zeros(6, np.float32)})
    checked = session.check_obs({**obs, "environment_state": np.zeros(7, np.float32)})
    assert checked["environment_state"].shape == (7,) and checked["instruction"] == "press the button"


def _recorded_episode(local, seed, steps=15):
    """The observations and actions of an in-process closed loop (all frames rendered)."""
    from pvi_pipeline.sim import make_env

    env = make_env(helpers.TASK, image_size=helpers.IMAGE_SIZE, render=True)
    obs = env.reset(seed)
    local.reset(env, None, seed)
    observations, actions = [], []
    for _ in range(steps):
        observations.append(obs)
        actions.append(local.act(obs))
        obs = env.step(actions[-1])
    env.close()
    return observations, np.stack(actions)


def test_concurrent_sessions_keep_their_own_history(served):
    """Three clients replay three recorded episodes at the same time (threads, one session
    each): every session's actions are those of its episode alone."""
    _, _, server, local = served
    seeds = [EVAL_SEED_BASE + 20 + i for i in range(3)]
    episodes = {s: _recorded_episode(local, s) for s in seeds}
    start = threading.Barrier(len(seeds))
    got: dict[int, np.ndarray] = {}
    errors: list[BaseException] = []

    def drive(seed):
        try:
            with PolicyClient(server.url) as client:
                wants = client.reset(seed=seed, task=helpers.TASK)["wants_frame"]
                start.wait(timeout=30)
                actions = []
                for obs in episodes[seed][0]:
                    msg = {"state": obs["state"], **({"images": obs["images"]} if wants else {})}
                    reply = client.act(msg)
                    actions.append(reply["action"])
                    wants = reply["wants_frame"]
                got[seed] = np.stack(actions)
        except BaseException as err:  # reported in the main thread
            errors.append(err)

    opened = server.sessions_opened
    threads = [threading.Thread(target=drive, args=(s,)) for s in seeds]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    assert server.sessions_opened == opened + len(seeds)
    for s in seeds:
        assert np.array_equal(got[s], episodes[s][1]), s
    assert not np.array_equal(got[seeds[0]], got[seeds[1]])


def test_idle_sessions_time_out_and_clients_report_dead_servers(served, tmp_path):
    from websockets.sync.server import serve

    _, _, server, _ = served
    # A second server on the same loaded model, with a short idle timeout.
    with PolicyServer(server.policy, server.metadata, session_timeout_s=0.3).start() as quick:
        client = PolicyClient(quick.url)
        time.sleep(0.8)
        with pytest.raises(UserError, match="closed the session.*4408.*idle for more than 0.3 s"):
            client.reset(seed=1, task=helpers.TASK)
        assert PolicyClient(quick.url).reset(seed=1, task=helpers.TASK)["type"] == "reset"  # others fine
    # A server that greets and then never answers: the client gives up after its timeout.
    mute = serve(lambda ws: ws.send(pack(server.metadata)) or time.sleep(1), "127.0.0.1", 0)
    threading.Thread(target=mute.serve_forever, daemon=True).start()
    port = mute.socket.getsockname()[1]
    client = PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=0.3)
    with pytest.raises(UserError, match="did not answer the reset request in 0.3 s"):
        client.reset(seed=1, task=helpers.TASK)
    mute.shutdown()
    with pytest.raises(UserError, match="cannot connect to the policy server at ws://127.0.0.1:"):
        PolicyClient(f"ws://127.0.0.1:{port}", open_timeout_s=2)
    with pytest.raises(UserError, match="not a websocket URL"):
        PolicyClient("http://127.0.0.1:1")


def test_shutdown_closes_open_sessions(served):
    _, _, server, _ = served
    other = PolicyServer(server.policy, server.metadata).start()
    client = PolicyClient(other.url)
    client.reset(seed=1, task=helpers.TASK)
    other.shutdown()
    assert not other._thread.is_alive()
    with pytest.raises(UserError, match="closed the session.*1001"):
        client.reset(seed=1, task=helpers.TASK)
    with pytest.raises(UserError, match="cannot connect"):
        PolicyClient(other.url, open_timeout_s=2)


def test_serve_command_answers_and_stops_on_sigterm(served, capsys):
    """The CLI command in this process: a client thread drives it, then sends SIGTERM."""
    import signal
    import socket

    from pvi_pipeline.stages.serve import command

    pvi, _, _, _ = served
    with socket.socket() as probe:  # a free port for --port
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    replies, errors = [], []

    def drive():
        try:
            for _ in range(200):  # until the command listens
                try:
                    client = PolicyClient(f"ws://127.0.0.1:{port}", open_timeout_s=2)
                    break
                except UserError:
                    time.sleep(0.05)
            with client:
                client.reset(seed=1, task=helpers.TASK)
                replies.append(client.act({"state": STATE, "images": _images()}))
        except BaseException as err:
            errors.append(err)
        finally:
            os.kill(os.getpid(), signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=drive)
    thread.start()
    command(
        run=pvi,
        host="127.0.0.1",
        port=port,
        device="cpu",
        action_steps=4,
        sample_steps=4,
        session_timeout=60,
        temporal_ensemble="off",
        token=None,
        allow_origin=[],
    )
    thread.join()
    assert not errors, errors
    assert replies[0]["chunk"].shape == (4, 14)
    out = capsys.readouterr().out
    assert (
        f"serving run-pvi (pvi; cameras cam_high, cam_left_wrist, cam_right_wrist; action_steps 4; cpu) on ws://127.0.0.1:{port}"
        in out
    )
    assert out.rstrip().endswith("server stopped")
    assert signal.getsignal(signal.SIGTERM) == before


@pytest.mark.slow
def test_serve_command_serves_and_stops_on_sigterm(served):
    import signal

    pvi, _, _, _ = served
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "pvi_pipeline",
            "serve",
            "--run",
            str(pvi),
            "--port",
            "0",
            "--action-steps",
            "4",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    watchdog = threading.Timer(120, proc.kill)  # a hung server fails the test instead of hanging it
    watchdog.start()
    try:
        lines = []
        for line in proc.stdout:  # log lines, then "serving run-pvi (...) on ws://127.0.0.1:PORT"
            lines.append(line)
            if line.startswith("serving "):
                break
        assert lines and lines[-1].startswith("serving run-pvi (pvi;"), "".join(lines)
        url = lines[-1].split(" on ")[-1].strip()
        with PolicyClient(url) as client:
            assert client.metadata["action_steps"] == 4
            client.reset(seed=1, task=helpers.TASK)
            reply = client.act({"state": STATE, "images": _images()})
            assert reply["action"].shape == (14,) and reply["chunk"].shape == (4, 14)
            proc.send_signal(signal.SIGTERM)
            rest = proc.communicate(timeout=30)[0]
        assert proc.returncode == 0, rest
        assert "server stopped" in rest
    finally:
        watchdog.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
