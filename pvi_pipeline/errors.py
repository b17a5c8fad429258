"""Errors a user can act on, and the exit codes the CLI gives them. The CLI prints them without a
traceback.

Exit codes of `pvi-pipeline` (the user guide's table; `cli.main` maps exceptions to them):

    0   ok (also when there was nothing left to do)
    1   some work units or rollouts failed; each is named in the summary (`PartialFailure`)
    2   bad input or a refusal: a bad flag, a corrupt file, another writer (`UserError`)
    3   internal error: a bug; the traceback is printed
    75  pre-empted: a checkpoint was saved, re-run to continue (`Preempted`)
"""

from __future__ import annotations

OK_EXIT_CODE = 0
FAILED_EXIT_CODE = 1
USER_ERROR_EXIT_CODE = 2
INTERNAL_ERROR_EXIT_CODE = 3
# sysexits' EX_TEMPFAIL: the stage stopped early on purpose and saved its progress; re-run to go on.
PREEMPTED_EXIT_CODE = 75


class UserError(Exception):
    """A problem with the user's input or environment (bad path, bad flag, corrupt file).

    The message must say what is wrong and where (file, episode, field) and, where it can,
    what to do about it.
    """


class PartialFailure(Exception):
    """The stage finished, but some of its units or rollouts failed (exit code 1).

    The message names what failed; the stage has already written what succeeded.
    """


class Preempted(Exception):
    """A stage stopped on a pre-emption signal (SIGTERM / SIGUSR1 / SIGINT) after saving a
    checkpoint.

    It is not a success: `train && eval` and the experiment orchestrator must not go on with a
    partial model. Re-running the same command continues from the checkpoint.
    """


def options_error(stage: str, err) -> UserError:
    """A pydantic ValidationError of a stage's options as a UserError: each bad field with its
    message, without pydantic's "Value error, " prefix."""
    parts = []
    for e in err.errors():
        field = ".".join(str(x) for x in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{field}: {msg}" if field else msg)
    return UserError(f"{stage}: {'; '.join(parts)}")


def check_device(device: str, flag: str = "--device") -> str:
    """`device` if torch can use it here, else a UserError naming the flag: cpu, cuda, cuda:N, mps.

    Call it before a stage writes anything, so a refused device leaves no config behind.
    """
    import torch

    name = str(device).strip()
    try:
        parsed = torch.device(name)
    except (RuntimeError, TypeError) as err:
        raise UserError(f"{flag} {device!r} is not a device (use cpu, cuda, cuda:N)") from err
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"{flag} {name}: CUDA is not available on this machine (use {flag} cpu)")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise UserError(
                f"{flag} {name}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}"
            )
    elif parsed.type == "mps":
        if not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
            raise UserError(f"{flag} {name}: MPS is not available on this machine (use {flag} cpu)")
    elif parsed.type != "cpu":
        raise UserError(f"{flag} {name}: unsupported device type {parsed.type!r} (use cpu, cuda, cuda:N)")
    return name


def check_range(flag: str, value, lo=None, hi=None) -> None:
    """UserError naming `flag` and its range when `value` is outside [lo, hi]."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        lo_s = "(-∞" if lo is None else f"[{lo}"
        hi_s = "∞)" if hi is None else f"{hi}]"
        raise UserError(f"{flag} {value} is out of range {lo_s}, {hi_s}")
