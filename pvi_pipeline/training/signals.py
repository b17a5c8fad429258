"""Pre-emption: SIGTERM / SIGUSR1 (clusters) and SIGINT (Ctrl-C) ask the loop to save a checkpoint
and exit cleanly (the CLI's exit code 75: re-run with --resume)."""

from __future__ import annotations

import signal
import threading

PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR1, signal.SIGINT)


class PreemptionFlag:
    """Context manager; `.requested` turns True once a pre-emption signal arrives.

    The handler only sets a flag: the loop finishes the current step, saves, and returns, so a
    checkpoint is never written from inside a signal handler. A second Ctrl-C stops at once
    (KeyboardInterrupt, no checkpoint), for a user who will not wait for the save.
    """

    def __init__(self) -> None:
        self.requested = False
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if signum == signal.SIGINT and self.signal_name == "SIGINT":
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = signal.Signals(signum).name

    def __enter__(self) -> PreemptionFlag:
        if threading.current_thread() is threading.main_thread():  # handlers only install there
            for sig in PREEMPT_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev)
        self._previous.clear()
