"""The policy server behind `pvi-pipeline serve`: one loaded run, one session per connection.

    with PolicyServer.from_run("runs/pvi", port=0) as server:   # port 0: a free port
        server.start()                                          # or serve_forever() in this thread
        print(server.url)                                       # ws://127.0.0.1:PORT

The run and its frozen encoders are loaded once (`RunPolicy.from_run`: the encoder identities are
checked against the run's records, as eval checks them). Each websocket connection is handled in
its own thread and gets a `Session`; planning takes the model lock, so sessions never run the
shared modules at the same time and each session's actions are those it would get alone.
See `docs/user_guide.md` ("Serving a policy") for the protocol.

Who may connect: a request with an Origin header (a browser page: any web page open on the
machine could otherwise drive the robot) is refused unless its origin is in `allowed_origins`;
robot clients send no Origin. With a `token`, every connection must send it as
"Authorization: Bearer <token>" (`PolicyClient(token=...)` or $PVI_SERVE_TOKEN).
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
import time
from http import HTTPStatus
from pathlib import Path

from pvi_pipeline.errors import UserError
from pvi_pipeline.serve.session import Session
from pvi_pipeline.serve.wire import MAX_MESSAGE_BYTES, PROTOCOL_VERSION, WireError, pack, unpack

log = logging.getLogger("pvi_pipeline.serve")

# Close code of a session that sent nothing for `session_timeout_s` (4000-4999: the application's).
IDLE_CLOSE_CODE = 4408
DEFAULT_SESSION_TIMEOUT_S = 300.0


def _dataset_views(roots: list[str]) -> list[str] | None:
    """Camera names of the first training dataset found on disk, in the stacking order."""
    from pvi_pipeline.schemas.keys import IMAGE_PREFIX, view_order

    for root in roots:
        info = Path(root) / "meta" / "info.json"
        if info.is_file():
            features = json.loads(info.read_text()).get("features", {})
            views = [k[len(IMAGE_PREFIX) :] for k in features if k.startswith(IMAGE_PREFIX)]
            if views:
                return view_order(views)
    return None


def run_metadata(run_dir: str | Path, policy) -> dict:
    """What a client needs to know before its first request (sent on every connect).

    views: the cameras the run was trained on (the sim's, when its datasets are not on disk);
    image_size: [H, W] of the training frames, or None; fps: the training datasets' rate,
    the default control rate of a reset; demo_seeds: the seeds of the training demos (eval keeps
    its rollout seeds apart from them). The run is named, never located: its folder stays private."""
    from pvi_pipeline.cache import CacheStore
    from pvi_pipeline.evaluation.run_info import describe_run, read_run_record
    from pvi_pipeline.schemas.keys import VIEWS

    info = describe_run(run_dir)
    record = read_run_record(run_dir)
    fps = None
    for ref in record.get("caches", []):
        datasets = CacheStore.open(ref["path"]).layout.datasets
        fps = fps or (datasets[0].fps if datasets else None)
    return {
        "type": "metadata",
        "protocol": PROTOCOL_VERSION,
        "run": policy.name,
        "checkpoint": policy.checkpoint,  # {"step", "weights_sha256"}: eval records it
        "method": info.method,
        "training_tasks": info.training_tasks,
        "demo_seeds": sorted(info.demo_seeds),
        "views": _dataset_views(info.datasets) or list(VIEWS),
        "image_size": list(info.image_size) if info.image_size else None,
        "fps": float(fps or 50.0),
        "state_dim": len(policy.stats["state"]["min"]),
        "action_dim": len(policy.stats["action"]["min"]),
        "env_state_dim": int(policy.env_state_dim),
        "action_horizon": int(policy.window.action_horizon),
        "action_steps": int(policy.action_steps),
        "sample_steps": int(policy.sample_steps),
        "temporal_ensemble": "off" if policy.ensemble is None else float(policy.ensemble),
        "encoders": [enc.name for enc in policy.encoders],
        "vlm": policy.vlm is not None,
        "device": str(policy.device),
    }


class PolicyServer:
    """A websocket server answering reset / act / metadata requests for one loaded `RunPolicy`."""

    def __init__(
        self,
        policy,
        metadata: dict,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        session_timeout_s: float = DEFAULT_SESSION_TIMEOUT_S,
        token: str | None = None,
        allowed_origins: list[str] | tuple[str, ...] = (),
    ):
        from websockets.sync.server import serve

        self.policy, self.session_timeout_s = policy, float(session_timeout_s)
        self.token, self.allowed_origins = token or None, set(allowed_origins)
        self.metadata = {**metadata, "session_timeout_s": self.session_timeout_s}
        self.model_lock = threading.Lock()
        self.sessions_opened = 0
        self._count_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        try:
            # No permessage-deflate: camera frames barely compress and deflate costs milliseconds.
            self._server = serve(
                self._handle,
                host,
                port,
                compression=None,
                max_size=MAX_MESSAGE_BYTES,
                process_request=self._admit,
            )
        except OSError as err:
            raise UserError(f"serve: cannot listen on {host}:{port} ({err}); pick another --port") from None
        bound_host, bound_port = self._server.socket.getsockname()[:2]
        bound_host = f"[{bound_host}]" if ":" in bound_host else bound_host  # IPv6
        self.url = f"ws://{bound_host}:{bound_port}"  # port 0 asks the OS for a free one

    @classmethod
    def from_run(
        cls,
        run_dir: str | Path,
        *,
        action_steps: int,
        sample_steps: int = 4,
        ensemble: float | None = None,
        device: str = "cpu",
        **server_options,
    ) -> PolicyServer:
        """ensemble: the sessions' default temporal ensembling (None: chunks as predicted);
        server_options: host, port, session_timeout_s, token, allowed_origins."""
        from pvi_pipeline.evaluation.runtime import RunPolicy

        policy = RunPolicy.from_run(
            run_dir, action_steps=action_steps, sample_steps=sample_steps, ensemble=ensemble, device=device
        )
        return cls(policy, run_metadata(run_dir, policy), **server_options)

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def start(self) -> PolicyServer:
        """Serve from a background thread (tests, notebooks); `shutdown` stops it."""
        self._thread = threading.Thread(target=self.serve_forever, name="pvi-serve", daemon=True)
        self._thread.start()
        return self

    def shutdown(self) -> None:
        """Stop accepting, close open sessions (code 1001, going away), wait for their handlers."""
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> PolicyServer:
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    # --- one connection ------------------------------------------------------------------------

    def _admit(self, connection, request):
        """None to go on with the handshake, or the HTTP refusal of a browser origin that is not
        allowed (403) or of a missing / wrong token (401)."""
        origin = request.headers.get("Origin")
        if origin is not None and origin not in self.allowed_origins:
            log.warning("refused a connection from origin %s", origin)
            return connection.respond(
                HTTPStatus.FORBIDDEN,
                f"origin {origin} is not allowed (browser pages may not drive this policy); "
                f"start the server with --allow-origin {origin} to allow it\n",
            )
        if self.token is not None:
            sent = request.headers.get("Authorization") or ""
            if not hmac.compare_digest(sent.encode(), f"Bearer {self.token}".encode()):
                log.warning("refused a connection without the token")
                return connection.respond(
                    HTTPStatus.UNAUTHORIZED,
                    "missing or wrong token: send the header 'Authorization: Bearer <token>' "
                    "(set $PVI_SERVE_TOKEN for pvi-pipeline clients)\n",
                )
        return None

    def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        with self._count_lock:
            self.sessions_opened += 1
            number = self.sessions_opened
        peer = ws.remote_address
        log.info("session %d from %s opened", number, peer)
        session = Session(self.policy, self.metadata, self.model_lock)
        requests = 0
        try:
            ws.send(pack(self.metadata))
            while True:
                try:
                    frame = ws.recv(timeout=self.session_timeout_s)
                except TimeoutError:
                    reason = f"idle for more than {self.session_timeout_s:g} s"
                    log.info("session %d: %s, closing", number, reason)
                    ws.close(IDLE_CLOSE_CODE, reason)
                    return
                requests += 1
                ws.send(pack(self._answer(session, frame, time.perf_counter())))
        except ConnectionClosed:
            pass
        finally:
            log.info("session %d closed after %d requests", number, requests)

    def _answer(self, session: Session, frame, received_at: float) -> dict:
        """The reply to one frame: its answer, or {"type": "error", "message": ...}."""
        try:
            msg = unpack(frame)
            kind = msg["type"]
            if kind == "act":
                return session.act(msg, received_at)
            if kind == "reset":
                return session.reset(msg)
            if kind == "metadata":
                return self.metadata
            raise WireError(f"message type {kind!r}: expected one of act, reset, metadata")
        except UserError as err:  # RequestError and its kinds carry a code
            return {"type": "error", "code": getattr(err, "code", "bad_request"), "message": str(err)}
        except Exception as err:  # a bug or a failing model: report it, keep serving
            log.exception("request failed")
            message = f"internal error ({type(err).__name__}: {err}); send a reset"
            return {"type": "error", "code": "internal", "message": message}
