"""Stopping a run on SIGINT or SIGTERM: the trainer finishes its update and saves a checkpoint,
then hands the signal on to the handler that was in place before the run, so a Ctrl-C still
raises KeyboardInterrupt and a SIGTERM still ends the process, only with nothing lost."""

from __future__ import annotations

import signal
import threading
from typing import Any

__all__ = ["StopFlag", "SignalStop", "hand_on", "stopped_message", "signal_stop_reason", "stopping_signal"]


class StopFlag:
    """SIGINT/SIGTERM set a flag; the loop finishes the current update, saves, and exits."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is not None:  # a second Ctrl-C: stop at once
            raise KeyboardInterrupt
        self.signal = signum

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


class SignalStop(BaseException):
    """A run stopped by a signal, its checkpoint saved: raised past the run's own cleanup (its
    lock, its files, its envs) to the public entry point, which hands the signal on. ``result``
    is what the entry point would have returned."""

    def __init__(self, signum: int, result: Any) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum, self.result = signum, result


def hand_on(stop: SignalStop) -> Any:
    """Deliver the signal to the handler the run had replaced; where that handler returns (or the
    signal is ignored), the run's result comes back."""
    signal.raise_signal(stop.signum)
    return stop.result


def signal_stop_reason(signum: int) -> str:
    """A run's ``stop_reason`` when ``signum`` stopped it: "stopped by SIGINT"."""
    return f"stopped by {signal.Signals(signum).name}"


def stopping_signal(stop_reason: str) -> signal.Signals | None:
    """The signal ``signal_stop_reason`` names in ``stop_reason``, or None for any other stop."""
    return signal.Signals[stop_reason.split()[-1]] if stop_reason.startswith("stopped by SIG") else None


def stopped_message(signum: int, run_dir: Any) -> str:
    return f"stopped by {signal.Signals(signum).name}: checkpoint saved; continue with: ascent train --resume {run_dir}"
