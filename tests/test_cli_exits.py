"""The exit-code table (errors.py) as `cli.run` applies it: one line for what the user can fix,
a traceback only for bugs."""

from __future__ import annotations

import errno

import pytest
import typer

from pvi_pipeline import cli
from pvi_pipeline.errors import (
    FAILED_EXIT_CODE,
    INTERNAL_ERROR_EXIT_CODE,
    PREEMPTED_EXIT_CODE,
    USER_ERROR_EXIT_CODE,
    PartialFailure,
    Preempted,
    UserError,
    check_device,
    check_range,
)


def _app_raising(exc: BaseException) -> typer.Typer:
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)

    @app.command("boom")
    def boom() -> None:
        raise exc

    @app.command("fine")
    def fine() -> None:
        print("fine")

    return app


@pytest.mark.parametrize(
    ("exc", "code", "prefix"),
    [
        (UserError("data/x.parquet: episode 3, field action: NaN"), USER_ERROR_EXIT_CODE, "error: data/x"),
        (PartialFailure("2 of 12 rollouts aborted"), FAILED_EXIT_CODE, "failed: 2 of 12"),
        (Preempted("saved step 40; re-run with --resume"), PREEMPTED_EXIT_CODE, "pre-empted: saved"),
        (
            PermissionError(errno.EACCES, "Permission denied", "runs/ro"),
            USER_ERROR_EXIT_CODE,
            "error: runs/ro",
        ),
        (OSError(errno.ENOSPC, "No space left on device", "runs/a"), USER_ERROR_EXIT_CODE, "error: runs/a"),
        (
            NotADirectoryError(errno.ENOTDIR, "Not a directory", "out/file"),
            USER_ERROR_EXIT_CODE,
            "error: out/",
        ),
    ],
)
def test_user_facing_errors_are_one_line(monkeypatch, capsys, exc, code, prefix):
    monkeypatch.setattr(cli, "app", _app_raising(exc))
    assert cli.run(["boom"]) == code
    err = capsys.readouterr().err.strip()
    assert err.startswith(prefix), err
    assert "Traceback" not in err and len(err.splitlines()) == 1


def test_a_bug_is_internal_error_with_traceback(monkeypatch, capsys):
    monkeypatch.setattr(cli, "app", _app_raising(ZeroDivisionError("division by zero")))
    assert cli.run(["boom"]) == INTERNAL_ERROR_EXIT_CODE
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error: ZeroDivisionError" in err


def test_oserror_of_a_bug_is_internal(monkeypatch, capsys):
    monkeypatch.setattr(cli, "app", _app_raising(OSError(errno.EBADF, "Bad file descriptor")))
    assert cli.run(["boom"]) == INTERNAL_ERROR_EXIT_CODE


def test_success_usage_error_and_ctrl_c(monkeypatch, capsys):
    monkeypatch.setattr(cli, "app", _app_raising(KeyboardInterrupt()))
    assert cli.run(["fine"]) == 0
    assert cli.run(["nope"]) == 2  # click's usage error
    assert cli.run(["boom"]) == 130
    assert "interrupted" in capsys.readouterr().err


def test_help_fits_100_columns():
    import subprocess
    import sys

    for stage in [name for name, _ in cli.COMMANDS]:
        out = subprocess.run(
            [sys.executable, "-m", "pvi_pipeline", stage, "--help"],
            capture_output=True,
            text=True,
            env={"COLUMNS": "200", "PATH": "", "MUJOCO_GL": "egl"},
        )
        assert out.returncode == 0, (stage, out.stderr)
        wide = [line for line in out.stdout.splitlines() if len(line) > 100]
        assert not wide, (stage, wide)


def test_check_device_and_range():
    assert check_device("cpu") == "cpu"
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="--device cuda: CUDA is not available"):
            check_device("cuda")
    with pytest.raises(UserError, match="not a device"):
        check_device("gpu0")
    with pytest.raises(UserError, match=r"--frames 0 is out of range \[1, 64\]"):
        check_range("--frames", 0, 1, 64)
    check_range("--frames", 8, 1, 64)


def test_experiment_step_with_nonzero_exit_stops_the_plan(monkeypatch):
    """A step that exits 1 (e.g. extract with failed units) must not let later steps run."""
    from pvi_pipeline.stages.experiment import run_cli

    monkeypatch.setattr(cli, "app", _app_raising(typer.Exit(1)))
    with pytest.raises(PartialFailure, match="exited with code 1"):
        run_cli(["boom"])
    run_cli(["fine"])  # exit code 0 goes on


def test_every_writing_stage_refuses_an_out_that_is_a_file_or_read_only(tmp_path, monkeypatch, capsys):
    """Item 12 of issue #31 for all the stages at once: one line, exit code 2, nothing written.
    (The stages' own tests run them further; here each is refused before it reads its inputs.)"""
    import os

    afile = tmp_path / "afile"
    afile.write_text("x")
    readonly = tmp_path / "ro"
    readonly.mkdir()
    access = os.access  # the tests run as root, which may write anywhere: fake a read-only folder

    def read_only(path, mode, **kw):
        return access(path, mode, **kw) and not (str(path) == str(readonly) and mode & os.W_OK)

    monkeypatch.setattr(os, "access", read_only)
    missing = str(tmp_path / "missing")
    stages = {
        "demos": ["demos", "--task", "press_button", "--episodes", "1", "--out"],
        "extract": ["extract", "--dataset", missing, "--out"],
        "train": ["train", "--cache", missing, "--method", "base", "--out"],
        "eval": ["eval", "--policy", "zero", "--task", "press_button", "--episodes", "1", "--out"],
        "report": ["report", missing, "--out"],
        "quickstart": ["quickstart", "--out"],
        "experiment": ["experiment", "quickstart", "--out"],
    }
    for stage, argv in stages.items():
        for out in (afile, readonly / "sub"):
            capsys.readouterr()
            assert cli.run([*argv, str(out)]) == 2, (stage, out)
            err = capsys.readouterr().err.strip()
            assert f"--out {out}" in err and len(err.splitlines()) == 1, (stage, err)
    assert afile.read_text() == "x" and list(readonly.iterdir()) == []
