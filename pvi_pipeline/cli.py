"""The `pvi-pipeline` command line. Each command lives in `pvi_pipeline/stages/<name>.py`."""

from __future__ import annotations

import errno
import importlib
import os
import sys
import traceback

import typer

from pvi_pipeline.errors import (
    FAILED_EXIT_CODE,
    INTERNAL_ERROR_EXIT_CODE,
    PREEMPTED_EXIT_CODE,
    USER_ERROR_EXIT_CODE,
    PartialFailure,
    Preempted,
    UserError,
)

os.environ.setdefault("MUJOCO_GL", "egl")

app = typer.Typer(
    help=(
        "Plug-in Visual Injection for VLA action experts.\n\n"
        "Stages: demos (scripted MuJoCo demos as LeRobot datasets) -> extract (frozen V-JEPA2 / "
        "DINOv2 / VLM features into a Zarr cache) -> train (PVI and the other injection methods "
        "from the cache) -> eval (closed-loop MuJoCo rollouts) -> report. "
        "`pvi-pipeline quickstart` runs them all on CPU defaults."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # Markdown, not rich markup: rich markup swallows "[tensorboard]"-style brackets in option help;
    # markdown keeps them and shows the option groups (rich_help_panel).
    rich_markup_mode="markdown",
    context_settings={"max_content_width": 100, "terminal_width": 100},
)
# `--help` fits 100 columns whatever the terminal says (rich reads this when it renders help).
os.environ.setdefault("TERMINAL_WIDTH", "100")

# (command name, module under pvi_pipeline.stages). One line per stage.
COMMANDS: list[tuple[str, str]] = [
    ("tasks", "tasks"),
    ("demos", "demos"),
    ("extract", "extract"),
    ("train", "train"),
    ("eval", "eval"),
    ("serve", "serve"),
    ("report", "report"),
    ("params", "params"),
    ("status", "status"),
    ("probe", "probe"),
    ("experiment", "experiment"),
    ("quickstart", "quickstart"),
]


def _register() -> None:
    for name, module in COMMANDS:
        mod = importlib.import_module(f"pvi_pipeline.stages.{module}")
        app.command(name)(mod.command)


_register()


# OSErrors that come from the user's environment (permissions, a full disk, a path of the wrong
# kind), not from a bug: one line naming the path, exit code 2.
_ENVIRONMENT_ERRNOS = {
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENOSPC,
    errno.EDQUOT,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.EEXIST,
    errno.ENOENT,
    errno.ENAMETOOLONG,
    errno.EMFILE,
}


# typer >= 0.20 vendors click (typer._click); take its classes from typer's own public ones.
_CLICK_EXCEPTION = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _error(kind: str, message: str, color: str) -> None:
    typer.secho(f"{kind}: {message}", fg=color, err=True)


def run(argv: list[str] | None = None) -> int:
    """Run the CLI on `argv` (default: sys.argv[1:]) and return its exit code (errors.py's table).

    User errors, pre-emption and partial failures print one line; only an internal error (a bug)
    prints a traceback.
    """
    try:
        rc = app(args=argv, standalone_mode=False)
        rc = rc if isinstance(rc, int) else 0
        if rc == 130:  # typer turns Ctrl-C into a silent exit code 130
            _interrupted()
        return rc
    except typer.Exit as err:
        return err.exit_code
    except _CLICK_EXCEPTION as err:  # a bad flag: click's usage message, exit code 2
        err.show()
        return err.exit_code
    except (typer.Abort, KeyboardInterrupt):
        _interrupted()
        return 130
    except UserError as err:
        _error("error", str(err), typer.colors.RED)
        return USER_ERROR_EXIT_CODE
    except PartialFailure as err:
        _error("failed", str(err), typer.colors.RED)
        return FAILED_EXIT_CODE
    except Preempted as err:
        _error("pre-empted", str(err), typer.colors.YELLOW)
        return PREEMPTED_EXIT_CODE
    except OSError as err:
        if err.errno not in _ENVIRONMENT_ERRNOS:
            return _internal(err)
        where = err.filename if err.filename else ""
        text = f"{where}: {err.strerror or err}" if where else str(err)
        _error("error", text, typer.colors.RED)
        return USER_ERROR_EXIT_CODE
    except Exception as err:  # noqa: BLE001 - the last resort: a bug, shown with its traceback
        return _internal(err)


def _interrupted() -> None:
    _error("interrupted", "stopped by Ctrl-C; re-run the same command to continue", typer.colors.YELLOW)


def _internal(err: BaseException) -> int:
    traceback.print_exception(err)
    _error(
        "internal error",
        f"{type(err).__name__}: {err} (a bug in pvi-pipeline; please report it with the traceback above)",
        typer.colors.RED,
    )
    return INTERNAL_ERROR_EXIT_CODE


def main() -> None:
    sys.exit(run())
