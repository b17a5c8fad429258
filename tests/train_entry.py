"""`python tests/train_entry.py train ...`: the train command on its own Typer app (for subprocess
and torchrun tests; the real CLI registers the same function)."""

import sys

import torch
import typer

from pvi_pipeline.errors import PREEMPTED_EXIT_CODE, Preempted, UserError
from pvi_pipeline.stages.train import command

app = typer.Typer(pretty_exceptions_enable=False)
app.command("train")(command)


@app.command("noop")
def _noop() -> None:  # keeps `train` a sub-command
    pass


if __name__ == "__main__":
    torch.set_num_threads(1)
    try:
        app()
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except Preempted as err:
        print(f"pre-empted: {err}", file=sys.stderr)
        sys.exit(PREEMPTED_EXIT_CODE)
