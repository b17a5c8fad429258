"""`pvi-pipeline serve`: answer "observation in, action out" requests for a trained run.

    pvi-pipeline serve --run runs/pvi --port 8765
    pvi-pipeline serve --run runs/pvi --host 0.0.0.0 --port 8765 --device cuda --token "$TOKEN"
    pvi-pipeline eval --server ws://127.0.0.1:8765 --episodes 10 --out evals/pvi

Loads the run and the frozen encoders it was trained on (identities checked as eval checks
them), then serves websocket sessions until Ctrl-C or SIGTERM: one frame history per connection,
msgpack messages (docs/user_guide.md, "Serving a policy"). Sessions execute chunks as in-process
eval does unless a reset asks otherwise (4 actions per chunk, ACT temporal ensembling m = 0.01).
Browser pages (requests with an Origin header) are refused unless --allow-origin names them;
with --token (or $PVI_SERVE_TOKEN) every client must send the token. Writes nothing.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path

import typer

from pvi_pipeline.serve import TOKEN_ENV

_SERVER = "Server"
_POLICY = "Policy execution (defaults of each session)"
_ACCESS = "Access"


def command(
    run: Path = typer.Option(
        ..., "--run", help="Trained run directory (`pvi-pipeline train --out`).", rich_help_panel=_SERVER
    ),
    host: str = typer.Option(
        "127.0.0.1", "--host", help="Interface to listen on (0.0.0.0: all).", rich_help_panel=_SERVER
    ),
    port: int = typer.Option(
        8765, "--port", help="TCP port (0: a free one, printed at start).", rich_help_panel=_SERVER
    ),
    device: str = typer.Option(
        "cpu", "--device", help="Torch device of the policy and encoders.", rich_help_panel=_SERVER
    ),
    session_timeout: float = typer.Option(
        300.0,
        "--session-timeout",
        help="Close a session that sends nothing for this many seconds.",
        rich_help_panel=_SERVER,
    ),
    action_steps: int = typer.Option(
        None,
        "--action-steps",
        help="Actions executed per chunk (default: 4 with temporal ensembling, else 8).",
        rich_help_panel=_POLICY,
    ),
    sample_steps: int = typer.Option(
        4, "--sample-steps", help="Euler steps of the flow-matching sampler.", rich_help_panel=_POLICY
    ),
    temporal_ensemble: str = typer.Option(
        None,
        "--temporal-ensemble",
        metavar="M|off",
        help="ACT temporal ensembling with weight decay m, as `eval --run` does by default (0.01); "
        "'off' executes chunks as predicted. A reset may ask for other settings.",
        rich_help_panel=_POLICY,
    ),
    token: str = typer.Option(
        None,
        "--token",
        envvar=TOKEN_ENV,
        help="Secret every client must send (header 'Authorization: Bearer TOKEN'; pvi-pipeline "
        f"clients read ${TOKEN_ENV}). Default: no token.",
        rich_help_panel=_ACCESS,
        show_envvar=False,
    ),
    allow_origin: list[str] = typer.Option(
        None,
        "--allow-origin",
        help="Browser origin (e.g. http://localhost:3000) allowed to connect; repeat for several. "
        "Requests with any other Origin header are refused; robot clients send none.",
        rich_help_panel=_ACCESS,
    ),
) -> None:
    """Serve a trained run over websockets (msgpack): per-session frame history, action chunks."""
    from pvi_pipeline.errors import check_device
    from pvi_pipeline.evaluation.config import resolve_execution
    from pvi_pipeline.serve.server import PolicyServer

    check_device(device)
    action_steps, ensemble = resolve_execution(
        ensembles=True, action_steps=action_steps, temporal_ensemble=temporal_ensemble
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    server = PolicyServer.from_run(
        run,
        action_steps=action_steps,
        sample_steps=sample_steps,
        ensemble=ensemble,
        device=device,
        host=host,
        port=port,
        session_timeout_s=session_timeout,
        token=token,
        allowed_origins=allow_origin or [],
    )
    typer.echo(_serving_line(server.metadata, server.url, token is not None))
    if not token and host not in ("127.0.0.1", "localhost", "::1"):
        typer.echo(
            f"warning: listening on {host} without --token: anyone who can reach it can drive the policy"
        )

    def _stop(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)  # SIGTERM stops it as Ctrl-C does
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.shutdown()
        signal.signal(signal.SIGTERM, previous)
    typer.echo("server stopped")


def _serving_line(meta: dict, url: str, with_token: bool) -> str:
    ensemble = meta["temporal_ensemble"]
    steps = f"action_steps {meta['action_steps']}"
    if ensemble != "off":
        steps += f", temporal ensemble m={ensemble:g}"
    access = "; token required" if with_token else ""
    return (
        f"serving {meta['run']} ({meta['method']}; cameras {', '.join(meta['views'])}; "
        f"{steps}; {meta['device']}{access}) on {url}"
    )
