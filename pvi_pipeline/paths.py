"""Checks of output paths that every stage runs before it writes anything."""

from __future__ import annotations

import os
from pathlib import Path

from pvi_pipeline.errors import UserError


def check_out_folder(
    out: str | os.PathLike, what: str, flag: str = "--out", writable: bool = True, create: bool = False
) -> None:
    """UserError naming `flag` unless `out` is, or can become, a folder this process writes:
    not a file, no file above it, and (with `writable`) the nearest existing folder writable.

    what:   the folder's role in the message ("the dataset", "the cache store", "the run").
    create: also make the folder (and its parents) now.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{flag} {out}: is a file, not a folder; give a folder for {what}")
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir():
        raise UserError(f"{flag} {out}: {existing} is a file, not a folder")
    if writable and not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(
            f"{flag} {out}: {existing} is not writable (read-only, or another user's); "
            f"choose another {flag} or fix its permissions"
        )
    if create:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise UserError(
                f"{flag} {out}: cannot create the folder ({err.strerror}); choose another {flag}"
            ) from None
