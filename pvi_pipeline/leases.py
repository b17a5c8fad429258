"""Leases on shared storage: at most one live holder per name, across processes and machines.

    <folder>/<name>/g<N>.json   a claim: host, host_id, pid, start, time. The highest
                                generation N holds the name; its mtime is renewed while the
                                holder works.

Claiming is an exclusive create of generation 0: the claim is written to a private temp file
and hard-linked into place (link fails if the name exists, also on NFS), so exactly one of
several contenders wins and no reader ever sees an empty lease. Taking over a lease that was
not renewed for `timeout_s`, or whose holder on this host has died, is the same exclusive
create of generation N+1. A holder that finds a higher generation than its own has lost the
name and must not commit.

Whose process a lease names: containers often share a hostname, so a holder is identified by
`host_id()` (the kernel's boot id and the pid namespace: pids mean the same process only where
both are equal), its pid, and the pid's start time (a reused pid has another one). A holder
whose host_id is not ours is judged by its renewals alone. Leases written before these fields
existed are judged as before: same hostname, pid alive.

The extract ledger leases one name per work unit; `OwnerLock` leases a whole output folder
(a run directory, an eval folder) to one writer.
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

from pvi_pipeline.errors import UserError


@dataclass
class Lease:
    """A held claim on one name. `renew()` keeps it alive; `is_current()` checks it was not taken."""

    leases: Leases
    name: str
    generation: int
    path: Path
    _keeper: threading.Thread | None = field(default=None, repr=False)
    _stop: threading.Event = field(default_factory=threading.Event, repr=False)

    @property
    def unit(self) -> str:  # the extract ledger's word for the name
        return self.name

    def renew(self) -> None:
        try:
            os.utime(self.path)
        except FileNotFoundError:
            pass  # released or cleaned up; is_current() reports it

    def is_current(self) -> bool:
        return self.leases.generations(self.name)[-1:] == [self.generation]

    def keep_alive(self, every_s: float) -> None:
        """Renew from a daemon thread every `every_s` seconds until `release()`."""

        def loop() -> None:
            while not self._stop.wait(every_s):
                self.renew()

        self._keeper = threading.Thread(target=loop, name=f"lease-{self.name}", daemon=True)
        self._keeper.start()

    def release(self) -> None:
        """Stop renewing and remove this name's lease files (if we still hold it)."""
        self._stop.set()
        if self._keeper is not None:
            self._keeper.join()
        if self.is_current():
            shutil.rmtree(self.leases.folder / self.name, ignore_errors=True)


class Leases:
    """The leases under one folder. `timeout_s`: a lease not renewed for this long is taken over."""

    def __init__(self, folder: str | os.PathLike, timeout_s: float = 600.0):
        self.folder = Path(folder)
        self.timeout_s = float(timeout_s)

    def generations(self, name: str) -> list[int]:
        try:
            names = os.listdir(self.folder / name)
        except FileNotFoundError:
            return []
        return sorted(int(n[1:-5]) for n in names if n.startswith("g") and n.endswith(".json"))

    def _path(self, name: str, generation: int) -> Path:
        return self.folder / name / f"g{generation:06d}.json"

    def _create(self, name: str, generation: int) -> Lease | None:
        """Exclusive create of a complete lease (temp file + hard link); a full disk leaves none."""
        path = self._path(name, generation)
        path.parent.mkdir(parents=True, exist_ok=True)
        info = {
            "host": socket.gethostname(),
            "host_id": host_id(),
            "pid": os.getpid(),
            "start": process_start(os.getpid()),
            "time": time.time(),
            "generation": generation,
        }
        tmp = path.parent / f".{path.name}.{uuid.uuid4().hex}.tmp"
        try:
            with open(tmp, "w") as f:
                json.dump(info, f)
            os.link(tmp, path)
        except FileExistsError:
            return None
        except OSError as err:
            raise OSError(err.errno, f"cannot write the lease of {name} ({err.strerror})", str(path)) from err
        finally:
            tmp.unlink(missing_ok=True)
        return Lease(self, name, generation, path)

    def claim(self, name: str) -> Lease | None:
        """Claim `name`, or take over its lease if that is stale. None if someone else holds it
        (or won the race)."""
        gens = self.generations(name)
        if not gens:
            lease = self._create(name, 0)
            return lease if lease is not None and lease.is_current() else None
        top = gens[-1]
        try:
            age = time.time() - os.stat(self._path(name, top)).st_mtime
        except FileNotFoundError:
            return self.claim(name) if self.generations(name) != gens else None
        if age < self.timeout_s and not self._holder_is_dead(name, top):
            return None
        return self._create(name, top + 1)

    def _holder_is_dead(self, name: str, generation: int) -> bool:
        """True if the lease's holder provably no longer runs (a killed holder on this machine is
        taken over at once instead of after `timeout_s`), or the lease cannot be read (leases
        appear complete, so an unreadable one, e.g. left by an older version that created the
        file before writing it, holds nothing)."""
        try:
            info = json.loads(self._path(name, generation).read_text())
        except FileNotFoundError:
            return False
        except (json.JSONDecodeError, UnicodeDecodeError):
            return True
        return holder_is_dead(info)

    def lease_info(self, name: str) -> dict[str, Any] | None:
        """The current holder's host, pid, time, age_s and whether it is stale; None if unheld."""
        gens = self.generations(name)
        if not gens:
            return None
        path = self._path(name, gens[-1])
        try:
            info = json.loads(path.read_text())
            info["age_s"] = time.time() - os.stat(path).st_mtime
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        info["stale"] = info["age_s"] >= self.timeout_s or self._holder_is_dead(name, gens[-1])
        return info

    def claimed(self) -> dict[str, dict[str, Any]]:
        names = sorted(os.listdir(self.folder)) if self.folder.exists() else []
        return {n: info for n in names if (info := self.lease_info(n)) is not None}


# -- who holds a lease ----------------------------------------------------------------------------

_BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


def host_id() -> str | None:
    """This process's host as far as pids go: '<boot id>/<pid namespace>', or None off Linux.

    The boot id is random per kernel boot, so two machines (or containers on two machines) that
    share a hostname still differ; the pid namespace tells containers on one kernel apart, whose
    pids name different processes."""
    try:
        boot = _BOOT_ID.read_text().strip()
        namespace = os.readlink("/proc/self/ns/pid")
    except OSError:
        return None
    return f"{boot}/{namespace}"


def process_start(pid: int) -> int | None:
    """Start time of `pid` (clock ticks after boot, /proc/<pid>/stat field 22); None if there is no
    such process, or it is a zombie (it has exited, and its parent has not reaped it yet)."""
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text()
    except (OSError, ValueError):
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) ": field 3 (state) onwards
    if fields[0] in ("Z", "X"):
        return None
    return int(fields[22 - 3])


def holder_is_dead(info: dict[str, Any]) -> bool:
    """True only when the holder ran on this host and its process is gone (or its pid now names
    another process). A holder on another host, or one we cannot check, counts as alive."""
    try:
        pid = int(info["pid"])
    except (KeyError, TypeError, ValueError):
        return False
    here = host_id()
    if "host_id" not in info or (info["host_id"] is None and here is None):
        return _old_style_dead(info, pid)  # an older lease, or no /proc here: hostname and pid
    if info["host_id"] != here:
        return False  # another machine, or another container's pids: its renewals decide
    start = process_start(pid)
    return start is None or (info.get("start") is not None and start != info["start"])


def _old_style_dead(info: dict[str, Any], pid: int) -> bool:
    """Leases without host_id (older versions, or hosts without /proc): same hostname, pid gone."""
    if info.get("host") != socket.gethostname():
        return False
    if Path("/proc/self/stat").exists():
        return process_start(pid) is None  # also a zombie: it has exited
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


class OwnerLock:
    """Exclusive, stale-safe ownership of one output folder by one writer process.

        with OwnerLock(out, what="train run"):
            ...   # write out/

    The lease lives beside the folder (`.<name>.lock/`), so `--overwrite` may delete the folder
    itself. It is renewed every `renew_s` from a daemon thread; a second writer is refused with
    the holder named, and takes over only when the holder is provably gone (its process is gone
    from this host: see `holder_is_dead`) or has not renewed for `timeout_s` (a holder on another machine that died).
    """

    def __init__(self, folder: str | os.PathLike, what: str, timeout_s: float = 120.0, renew_s: float = 10.0):
        folder = Path(folder).absolute()
        self.folder, self.what, self.renew_s = folder, what, renew_s
        self.leases = Leases(folder.parent / f".{folder.name}.lock", timeout_s)
        self.lease: Lease | None = None

    def __enter__(self) -> OwnerLock:
        self.leases.folder.parent.mkdir(parents=True, exist_ok=True)
        self.lease = self.leases.claim("owner")
        if self.lease is None:
            info = self.leases.lease_info("owner") or {}
            since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info.get("time", 0)))
            raise UserError(
                f"{self.folder}: another {self.what} is writing here (host {info.get('host', '?')}, "
                f"pid {info.get('pid', '?')}, since {since}, renewed {info.get('age_s', 0):.0f} s ago); "
                f"wait for it, or stop it first (a holder that died is taken over after "
                f"{self.leases.timeout_s:.0f} s without renewal, at once on its own host)"
            )
        self.lease.keep_alive(self.renew_s)
        return self

    def __exit__(self, *exc) -> None:
        if self.lease is not None:
            self.lease.release()
            self.lease = None
        try:
            self.leases.folder.rmdir()  # empty once released; left if another holder took over
        except OSError:
            pass
