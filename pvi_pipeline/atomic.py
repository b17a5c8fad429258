"""Atomic file writes: write a private temp sibling, then rename it over the target.

Readers see the old file or the new one, never half of one, and concurrent writers never share a
temp file (its name holds the pid and a random part). Temp names start with "." and end with the
given suffix (".tmp" by default), which is what the stores' litter sweeps look for.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def temp_path(path: Path, suffix: str = ".tmp") -> Path:
    """`.NAME.<pid>-<hex>SUFFIX` beside `path`: unique to this process and call."""
    return path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}")


@contextmanager
def replacing(path: str | os.PathLike, suffix: str = ".tmp", fsync: bool = False) -> Iterator[Path]:
    """Yield a temp path to write; when the block succeeds it replaces `path` (parents created,
    fsynced first with `fsync`); when it fails the temp file is removed and `path` is untouched.

        with replacing(out / "video.mp4", suffix=".tmp.mp4") as tmp:
            write_video(tmp, frames, fps)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        if err.filename:  # open() names its file; a full disk on write() or flush() does not
            raise
        raise OSError(err.errno, f"{err.strerror} (writing {path})", str(path)) from err
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: str | os.PathLike, text: str, fsync: bool = False) -> None:
    with replacing(path, fsync=fsync) as tmp:
        tmp.write_text(text)


def write_json_atomic(
    path: str | os.PathLike, obj: Any, *, indent: int = 2, sort_keys: bool = False, fsync: bool = False
) -> None:
    """JSON (non-JSON values such as paths written with str) through `replacing`."""
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, default=str), fsync=fsync)
