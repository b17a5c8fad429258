"""The work-unit ledger: who works on which episode, and which episodes are committed.

Everything lives in plain files under `<store>/_ledger/`, so local processes, Dask workers and
independent `pvi-pipeline extract` processes on other machines (shared file system) all
coordinate the same way:

    _ledger/units.json              the unit list (written once by the coordinator)
    _ledger/leases/<unit>/g<N>.json a claim: host, pid, time. The highest generation N holds the
                                    unit; its mtime is renewed while the holder works.
    _ledger/done/<unit>.json        the commit marker (written last, temp + os.replace)
    _ledger/failed/<unit>.json      why the unit's last attempt failed

Claiming is an exclusive create (`O_CREAT | O_EXCL`) of generation 0; taking over a lease that
was not renewed for `timeout_s` (or whose holder on this host has died) is an exclusive create
of generation N+1, so exactly one of
several contenders wins either way. A holder that finds a higher generation than its own has
lost the unit and must not commit it.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

LEDGER_DIR = "_ledger"


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temp file + fsync + os.replace: readers see the old or the new file."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


@dataclass
class Lease:
    """A held claim on one unit. `renew()` keeps it alive; `is_current()` checks it was not taken."""

    ledger: Ledger
    unit: str
    generation: int
    path: Path
    _keeper: threading.Thread | None = field(default=None, repr=False)
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)

    def renew(self) -> None:
        try:
            os.utime(self.path)
        except FileNotFoundError:
            pass  # released or cleaned up; is_current() reports it

    def is_current(self) -> bool:
        return self.ledger._generations(self.unit)[-1:] == [self.generation]

    def keep_alive(self, every_s: float) -> None:
        """Renew from a daemon thread every `every_s` seconds until `release()`."""

        def loop() -> None:
            while not self._stop.wait(every_s):
                self.renew()

        self._keeper = threading.Thread(target=loop, name=f"lease-{self.unit}", daemon=True)
        self._keeper.start()

    def release(self) -> None:
        """Stop renewing and remove this unit's lease files (if we still hold it)."""
        self._stop.set()
        if self._keeper is not None:
            self._keeper.join()
        if self.is_current():
            shutil.rmtree(self.ledger.root / "leases" / self.unit, ignore_errors=True)


class Ledger:
    """File-based ledger of one store. `timeout_s`: a lease older than this is taken over."""

    def __init__(self, store_path: str | os.PathLike, timeout_s: float = 600.0):
        self.root = Path(store_path) / LEDGER_DIR
        self.timeout_s = float(timeout_s)

    @staticmethod
    def initialize(store_path: Path, units: list[dict[str, Any]]) -> None:
        """Coordinator only: create the ledger folders and the unit list."""
        root = Path(store_path) / LEDGER_DIR
        for sub in ("leases", "done", "failed"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        write_json_atomic(root / "units.json", units)

    def units(self) -> list[dict[str, Any]]:
        return read_json(self.root / "units.json")

    # -- leases ------------------------------------------------------------------------------

    def _generations(self, unit: str) -> list[int]:
        folder = self.root / "leases" / unit
        try:
            names = os.listdir(folder)
        except FileNotFoundError:
            return []
        return sorted(int(n[1:-5]) for n in names if n.startswith("g") and n.endswith(".json"))

    def _create(self, unit: str, generation: int) -> Lease | None:
        folder = self.root / "leases" / unit
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"g{generation:06d}.json"
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return None
        info = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "time": time.time(),
            "generation": generation,
        }
        with os.fdopen(fd, "w") as f:
            json.dump(info, f)
        return Lease(self, unit, generation, path)

    def claim(self, unit: str) -> Lease | None:
        """Claim `unit`, or take over its lease if that was not renewed for `timeout_s`.

        Returns None if someone else holds it (or won the race). The caller must still check
        `is_done(unit)` after a successful claim: the unit may have been committed meanwhile.
        """
        gens = self._generations(unit)
        if not gens:
            lease = self._create(unit, 0)
            if lease is not None and lease.is_current():
                return lease
            return None
        top = gens[-1]
        try:
            age = time.time() - os.stat(self.root / "leases" / unit / f"g{top:06d}.json").st_mtime
        except FileNotFoundError:
            return self.claim(unit) if self._generations(unit) != gens else None
        if age < self.timeout_s and not self._holder_is_dead(unit, top):
            return None
        return self._create(unit, top + 1)

    def _holder_is_dead(self, unit: str, generation: int) -> bool:
        """True if the lease was taken on this host by a process that no longer exists (a killed
        run on this machine is taken over at once instead of after `timeout_s`)."""
        try:
            info = read_json(self.root / "leases" / unit / f"g{generation:06d}.json")
        except (FileNotFoundError, json.JSONDecodeError):
            return False
        if info.get("host") != socket.gethostname():
            return False
        try:
            os.kill(int(info["pid"]), 0)
        except ProcessLookupError:
            return True
        except (PermissionError, KeyError, ValueError):
            return False
        return False

    def lease_info(self, unit: str) -> dict[str, Any] | None:
        gens = self._generations(unit)
        if not gens:
            return None
        path = self.root / "leases" / unit / f"g{gens[-1]:06d}.json"
        try:
            info = read_json(path)
            info["age_s"] = time.time() - os.stat(path).st_mtime
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        info["stale"] = info["age_s"] >= self.timeout_s or self._holder_is_dead(unit, gens[-1])
        return info

    def claimed(self) -> dict[str, dict[str, Any]]:
        folder = self.root / "leases"
        out = {}
        for unit in sorted(os.listdir(folder)) if folder.exists() else []:
            info = self.lease_info(unit)
            if info is not None:
                out[unit] = info
        return out

    # -- markers -----------------------------------------------------------------------------

    def done_path(self, unit: str) -> Path:
        return self.root / "done" / f"{unit}.json"

    def is_done(self, unit: str) -> bool:
        return self.done_path(unit).exists()

    def mark_done(self, unit: str, marker: dict[str, Any]) -> None:
        write_json_atomic(self.done_path(unit), marker)
        (self.root / "failed" / f"{unit}.json").unlink(missing_ok=True)

    def mark_failed(self, unit: str, reason: str) -> None:
        info = {
            "unit": unit,
            "reason": reason,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "time": time.time(),
        }
        write_json_atomic(self.root / "failed" / f"{unit}.json", info)

    def _read_all(self, sub: str) -> dict[str, dict[str, Any]]:
        folder = self.root / sub
        out = {}
        for name in sorted(os.listdir(folder)) if folder.exists() else []:
            if name.endswith(".json") and not name.startswith("."):
                try:
                    out[name[:-5]] = read_json(folder / name)
                except (FileNotFoundError, json.JSONDecodeError):
                    continue  # being replaced right now; os.replace makes this rare
        return out

    def done(self) -> dict[str, dict[str, Any]]:
        return self._read_all("done")

    def failed(self) -> dict[str, dict[str, Any]]:
        return self._read_all("failed")
