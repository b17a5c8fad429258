"""Clients of `pvi-pipeline serve`: a plain request/reply client and an `EvalPolicy` on top of it.

    with PolicyClient("ws://127.0.0.1:8765") as client:
        print(client.metadata["views"], client.metadata["action_steps"])
        reply = client.reset(seed=0, instruction="pick up the cube")
        while running:
            obs = {"state": state}                              # float32 [14]
            if reply["wants_frame"]:
                obs["images"] = {view: frame for view in client.metadata["views"]}  # uint8 [H, W, 3]
            reply = client.act(obs)
            robot.command(reply["action"])                      # float32 [14]

`RemotePolicy` is that loop as an eval policy: `pvi-pipeline eval --server URL` runs the MuJoCo
rollouts here and the run on the server, with the same actions as an in-process eval (it asks
for the same chunk execution, temporal ensembling included, in each reset).

A server started with a token needs it on connect: `token=`, or $PVI_SERVE_TOKEN.
"""

from __future__ import annotations

import os
import time

import numpy as np

from pvi_pipeline.errors import UserError
from pvi_pipeline.serve import TOKEN_ENV
from pvi_pipeline.serve.wire import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, pack, unpack

DEFAULT_TIMEOUT_S = 120.0  # a first plan on a GPU can take tens of seconds (kernel selection)


class ServerError(UserError):
    """The server refused a request (an error reply); the connection is still usable.
    `code`: the reply's error code ("bad_request", "non_finite_action", "internal")."""

    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


class PolicyClient:
    """One session on a policy server. `metadata` is the server's greeting (see `run_metadata`)."""

    def __init__(
        self,
        url: str,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        open_timeout_s: float = 10.0,
        token: str | None = None,
    ):
        from websockets.exceptions import InvalidStatus, InvalidURI, WebSocketException
        from websockets.sync.client import connect

        self.url, self.timeout_s = url, float(timeout_s)
        token = token or os.environ.get(TOKEN_ENV)
        headers = {"Authorization": f"Bearer {token}"} if token else None
        try:
            self._ws = connect(
                url,
                open_timeout=open_timeout_s,
                compression=None,
                max_size=MAX_MESSAGE_BYTES,
                additional_headers=headers,
            )
        except InvalidURI:
            raise UserError(f"--server {url!r}: not a websocket URL; expected ws://HOST:PORT") from None
        except InvalidStatus as err:  # the server's refusal (origin, token) says what to do
            body = err.response.body.decode(errors="replace").strip()
            raise UserError(
                f"policy server {url} refused the connection (HTTP {err.response.status_code}: {body})"
            ) from None
        except (OSError, TimeoutError, WebSocketException) as err:
            raise UserError(
                f"cannot connect to the policy server at {url} ({type(err).__name__}: {err}); "
                f"start one with `pvi-pipeline serve --run RUN --port PORT`"
            ) from None
        self.metadata = self._receive("connect")
        if self.metadata.get("type") != "metadata" or self.metadata.get("protocol") != PROTOCOL_VERSION:
            self.close()
            raise UserError(
                f"{url}: not a pvi-pipeline policy server of protocol {PROTOCOL_VERSION} "
                f"(greeting type {self.metadata.get('type')!r}, protocol {self.metadata.get('protocol')!r})"
            )

    def _receive(self, what: str) -> dict:
        from websockets.exceptions import ConnectionClosed

        try:
            frame = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            raise UserError(
                f"policy server {self.url} did not answer the {what} in {self.timeout_s:g} s"
            ) from None
        except ConnectionClosed as err:
            raise UserError(
                f"policy server {self.url} closed the session during the {what} ({err})"
            ) from None
        reply = unpack(frame)
        if reply["type"] == "error":
            raise ServerError(
                f"policy server {self.url} refused the {what}: {reply.get('message')}",
                code=str(reply.get("code") or "bad_request"),
            )
        return reply

    def request(self, message: dict) -> dict:
        """Send one message, return its reply; ServerError for an error reply."""
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(pack(message))
        except ConnectionClosed as err:
            raise UserError(f"policy server {self.url} closed the session ({err})") from None
        return self._receive(f"{message.get('type')} request")

    def reset(self, *, seed: int, instruction: str | None = None, task: str | None = None, **options) -> dict:
        """Start an episode. options: fps, action_steps, sample_steps, temporal_ensemble (a weight
        decay m or "off"), each defaulting to the server's.
        The reply: {"type": "reset", "action_steps", "sample_steps", "temporal_ensemble", "wants_frame"}."""
        fields = {"seed": int(seed), "instruction": instruction, "task": task, **options}
        return self.request({"type": "reset", **{k: v for k, v in fields.items() if v is not None}})

    def act(self, obs: dict) -> dict:
        """The next step. obs: state float32 [S], images {view: uint8 [H, W, 3]} (needed when the
        last reply said wants_frame), environment_state float32 [E] for low-dim runs.
        The reply: action float32 [A], t, planned, chunk [action_steps, A] (planning steps only:
        the new chunk as predicted; with temporal ensembling the executed actions average it with
        the older chunks), wants_frame (for the next step), timing (server seconds: decode,
        encoders, VLM, head). A non-finite action is never sent: ServerError with code
        "non_finite_action", and the episode needs a reset."""
        return self.request({"type": "act", "obs": obs})

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def fetch_metadata(url: str, *, timeout_s: float = 30.0, token: str | None = None) -> dict:
    """The server's metadata (run, views, action_steps, ...) from a short connection."""
    with PolicyClient(url, timeout_s=timeout_s, token=token) as client:
        return client.metadata


def run_info(metadata: dict):
    """The served run's `RunInfo` (what eval reads from a local run's config.json and caches)."""
    from pvi_pipeline.evaluation.run_info import RunInfo

    size = metadata.get("image_size")
    return RunInfo(
        method=metadata["method"],
        training_tasks=list(metadata["training_tasks"]),
        image_size=(int(size[0]), int(size[1])) if size else None,
        demo_seeds={int(s) for s in metadata["demo_seeds"]},
    )


class RemotePolicy:
    """A served run as an `EvalPolicy`: every env step goes to the server, frames only when wanted.

    action_steps / sample_steps / temporal_ensemble (a weight decay m, or "off"): sent with each
    reset (None: the server's defaults). A step the server refuses as non-finite raises
    `PolicyDiverged`: `run_rollout` aborts that rollout, as for an in-process NaN action.
    record_timing: keep (round trip s, the server's timing dict, planned) of every step in `timings`.
    """

    needs_images = True

    def __init__(
        self,
        url: str,
        *,
        action_steps: int | None = None,
        sample_steps: int | None = None,
        temporal_ensemble: float | str | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        record_timing: bool = False,
        token: str | None = None,
    ):
        self.client = PolicyClient(url, timeout_s=timeout_s, token=token)
        self.metadata = self.client.metadata
        self.name = self.metadata["run"]
        self.env_state_dim = int(self.metadata["env_state_dim"])
        self.action_steps, self.sample_steps = action_steps, sample_steps
        self.temporal_ensemble = temporal_ensemble
        self.timings: list[tuple[float, dict, bool]] | None = [] if record_timing else None

    def reset(self, env, task, seed: int) -> None:
        self._instruction = getattr(env, "instruction", None) or task.instruction
        reply = self.client.reset(
            seed=seed,
            instruction=self._instruction,
            fps=float(env.fps),
            action_steps=self.action_steps,
            sample_steps=self.sample_steps,
            temporal_ensemble=self.temporal_ensemble,
        )
        self._next_t, self._wants = 0, bool(reply["wants_frame"])

    def wants_frame(self, t: int) -> bool:
        """What the server said about step t (known for the next step only; True otherwise)."""
        return self._wants if t == self._next_t else True

    def act(self, obs: dict) -> np.ndarray:
        msg = {"state": np.asarray(obs["state"], dtype=np.float32)}
        if self._wants and obs.get("images"):
            msg["images"] = {v: np.ascontiguousarray(img) for v, img in obs["images"].items()}
        if self.env_state_dim:
            msg["environment_state"] = np.asarray(obs["environment_state"], dtype=np.float32)
        if obs.get("instruction") and obs["instruction"] != self._instruction:
            msg["instruction"] = obs["instruction"]
        from pvi_pipeline.evaluation.rollout import PolicyDiverged

        start = time.perf_counter()
        try:
            reply = self.client.act(msg)
        except ServerError as err:
            if err.code != "non_finite_action":
                raise
            raise PolicyDiverged(f"the server sent no action ({err})") from None
        if self.timings is not None:
            self.timings.append((time.perf_counter() - start, reply["timing"], bool(reply["planned"])))
        self._next_t, self._wants = int(reply["t"]) + 1, bool(reply["wants_frame"])
        return np.array(reply["action"], dtype=np.float32)  # a writable copy
