"""Errors a user can act on, and the exit codes the CLI gives them. The CLI prints them without a
traceback."""

# Exit codes of `pvi-pipeline` (documented in the user guide's reliability section).
USER_ERROR_EXIT_CODE = 2
# sysexits' EX_TEMPFAIL: the stage stopped early on purpose and saved its progress; re-run to go on.
PREEMPTED_EXIT_CODE = 75


class UserError(Exception):
    """A problem with the user's input or environment (bad path, bad flag, corrupt file).

    The message must say what is wrong and where (file, episode, field) and, where it can,
    what to do about it.
    """


class Preempted(Exception):
    """A stage stopped on a pre-emption signal (SIGTERM / SIGUSR1) after saving a checkpoint.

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
