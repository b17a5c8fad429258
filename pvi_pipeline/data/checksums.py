"""Content hashes of dataset files: sha256, each file hashed once per version.

Two records, both under `meta/`:

- `pvi_checksums.json`, the manifest `LeRobotWriter.finalize` writes last: the sha256 and size
  of every data parquet, mp4 and metadata file as the writer wrote them, and the episode count
  they cover. The reader checks files against it; datasets without one (written before it
  existed, or by LeRobot itself) are read without these checks.
- `pvi_hashes.json`, a cache of the reader's own hashes keyed by path and (size, mtime_ns), so a
  file is hashed once while it is unchanged. It is written atomically when the folder is
  writable; otherwise the hashes are kept for this process only (never an error). A file
  modified within `RACY_NS` of being hashed could keep both its size and its mtime, so such a
  hash is not reused (git's "racily clean" rule).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Iterable
from pathlib import Path

from pvi_pipeline.atomic import write_json_atomic
from pvi_pipeline.data.lerobot_format import DatasetError

MANIFEST_FILE = "meta/pvi_checksums.json"
HASH_CACHE_FILE = "meta/pvi_hashes.json"
RACY_NS = 2_000_000_000
_BLOCK = 1 << 20

# absolute path -> {"bytes", "mtime_ns", "sha256"}: this process's hashes, whatever the cache file.
_MEMO: dict[str, dict] = {}


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            h.update(block)
    return h.hexdigest()


def read_manifest(root: Path) -> dict | None:
    """The writer's manifest ({"episodes", "frames", "files": {relpath: {"bytes", "sha256"}}}),
    or None when the dataset has none."""
    path = root / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text())
    except (FileNotFoundError, NotADirectoryError):
        return None
    except (OSError, ValueError) as err:
        raise DatasetError(
            path, None, "checksums", f"unreadable ({err}); re-run the writer to rebuild it"
        ) from err
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise DatasetError(path, None, "files", "missing; re-run the writer to rebuild the manifest")
    return manifest


def _load_cache(path: Path) -> dict[str, dict]:
    try:
        files = json.loads(path.read_text()).get("files", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return files if isinstance(files, dict) else {}


def _save_cache(root: Path, files: dict[str, dict]) -> None:
    kept = {rel: e for rel, e in sorted(files.items()) if (root / rel).is_file()}
    try:
        write_json_atomic(root / HASH_CACHE_FILE, {"version": 1, "files": kept})
    except OSError:  # a read-only or full dataset folder: the hashes stay in this process
        pass


def _same_version(entry: dict | None, size: int, mtime_ns: int) -> bool:
    return bool(entry) and entry.get("bytes") == size and entry.get("mtime_ns") == mtime_ns


def _settled(st) -> bool:
    """Old enough that a later change must move its mtime (see RACY_NS)."""
    return time.time_ns() - st.st_mtime_ns > RACY_NS


def content_hashes(root: Path, paths: Iterable[Path], persist: bool = True) -> dict[Path, str]:
    """sha256 of each existing file of `paths` (all under `root`); missing files are left out.
    Unchanged files (same size and mtime_ns) reuse their earlier hash; new hashes go into the
    cache file with `persist`, else only into this process's memo."""
    saved: dict[str, dict] | None = None  # the cache file, read when first needed
    fresh = False
    out: dict[Path, str] = {}
    for path in paths:
        try:
            st = path.stat()
        except (FileNotFoundError, NotADirectoryError):
            continue
        key, rel = str(path.absolute()), path.relative_to(root).as_posix()
        entry = _MEMO.get(key)
        if not _same_version(entry, st.st_size, st.st_mtime_ns):
            saved = _load_cache(root / HASH_CACHE_FILE) if saved is None else saved
            entry = saved.get(rel)
        if not _same_version(entry, st.st_size, st.st_mtime_ns):
            entry = {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": file_sha256(path)}
            if _settled(st):
                saved[rel] = entry
                fresh = True
        if _settled(st):
            _MEMO[key] = entry
        out[path] = entry["sha256"]
    if fresh and persist:
        _save_cache(root, saved)
    return out
