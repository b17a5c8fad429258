"""`pvi-pipeline serve`: answer "observation in, action out" requests for a trained run.

    pvi-pipeline serve --run runs/pvi --port 8765
    pvi-pipeline serve --run runs/pvi --host 0.0.0.0 --port 8765 --device cuda
    pvi-pipeline eval --server ws://127.0.0.1:8765 --task transfer_cube --episodes 10 --out evals/pvi

Loads the run and the frozen encoders it was trained on (identities checked as eval checks
them), then serves websocket sessions until Ctrl-C or SIGTERM: one frame history per connection,
msgpack messages (docs/user_guide.md, "Serving a policy"). Writes nothing.
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path

import typer


def command(
    run: Path = typer.Option(..., "--run", help="Trained run directory (`pvi-pipeline train --out`)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Interface to listen on (0.0.0.0: all)."),
    port: int = typer.Option(8765, "--port", help="TCP port (0: a free one, printed at start)."),
    device: str = typer.Option("cpu", "--device", help="Torch device of the policy and encoders."),
    action_steps: int = typer.Option(
        None, "--action-steps", help="Actions executed per chunk unless a reset asks otherwise (default 8)."
    ),
    sample_steps: int = typer.Option(4, "--sample-steps", help="Euler steps of the flow-matching sampler."),
    session_timeout: float = typer.Option(
        300.0, "--session-timeout", help="Close a session that sends nothing for this many seconds."
    ),
) -> None:
    """Serve a trained run over websockets (msgpack): per-session frame history, action chunks."""
    from pvi_pipeline.evaluation.config import DEFAULT_ACTION_STEPS
    from pvi_pipeline.serve.server import PolicyServer

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    server = PolicyServer.from_run(
        run,
        action_steps=action_steps or DEFAULT_ACTION_STEPS,
        sample_steps=sample_steps,
        device=device,
        host=host,
        port=port,
        session_timeout_s=session_timeout,
    )
    meta = server.metadata
    typer.echo(
        f"serving {meta['run']} ({meta['method']}; cameras {', '.join(meta['views'])}; "
        f"action_steps {meta['action_steps']}; {meta['device']}) on {server.url}",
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
