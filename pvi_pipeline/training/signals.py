"""Cluster pre-emption: SIGTERM / SIGUSR1 ask the loop to save a checkpoint and exit cleanly."""

from __future__ import annotations

import signal
import threading

PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)


class PreemptionFlag:
    """Context manager; `.requested` turns True once a pre-emption signal arrives.

    The handler only sets a flag: the loop finishes the current step, saves, and returns, so a
    checkpoint is never written from inside a signal handler.
    """

    def __init__(self) -> None:
        self.requested = False
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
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
