"""The work-unit ledger: who works on which episode, and which episodes are committed.

Everything lives in plain files under `<store>/_ledger/`, so local processes, Dask workers and
independent `pvi-pipeline extract` processes on other machines (shared file system) all
coordinate the same way:

    _ledger/units.json              the unit list (written once by the coordinator)
    _ledger/leases/<unit>/g<N>.json a claim: host, host id, pid, start time. The highest
                                    generation N holds the unit; its mtime is renewed while the
                                    holder works.
    _ledger/done/<unit>.json        the commit marker (written last, temp + os.replace)
    _ledger/failed/<unit>.json      why the unit's last attempt failed

Leases are `pvi_pipeline.leases`: exactly one of several contenders wins a unit, a holder that
stops renewing (or dies on this host) is taken over, and a holder that lost its unit must not
commit it.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from pvi_pipeline import atomic
from pvi_pipeline.leases import Lease, Leases

LEDGER_DIR = "_ledger"


def write_json_atomic(path: Path, data: Any) -> None:
    """Ledger files: sorted keys, fsynced before the rename (a marker is the unit's commit)."""
    atomic.write_json_atomic(path, data, indent=1, sort_keys=True, fsync=True)


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


class Ledger:
    """File-based ledger of one store. `timeout_s`: a lease older than this is taken over."""

    def __init__(self, store_path: str | os.PathLike, timeout_s: float = 600.0):
        self.root = Path(store_path) / LEDGER_DIR
        self.timeout_s = float(timeout_s)
        self.leases = Leases(self.root / "leases", timeout_s)

    @staticmethod
    def initialize(store_path: Path, units: list[dict[str, Any]]) -> None:
        """Coordinator only: create the ledger folders and the unit list."""
        root = Path(store_path) / LEDGER_DIR
        for sub in ("leases", "done", "failed"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        write_json_atomic(root / "units.json", units)

    def units(self) -> list[dict[str, Any]]:
        return read_json(self.root / "units.json")

    # -- leases (see pvi_pipeline.leases) -------------------------------------------------------

    def claim(self, unit: str) -> Lease | None:
        """Claim `unit`, or take over its lease if that was not renewed for `timeout_s`.

        Returns None if someone else holds it (or won the race). The caller must still check
        `is_done(unit)` after a successful claim: the unit may have been committed meanwhile.
        """
        return self.leases.claim(unit)

    def lease_info(self, unit: str) -> dict[str, Any] | None:
        return self.leases.lease_info(unit)

    def claimed(self) -> dict[str, dict[str, Any]]:
        return self.leases.claimed()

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
