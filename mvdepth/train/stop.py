"""A graceful stop on SIGTERM and SIGINT: what SLURM preemption, ``docker stop``, Kubernetes
and Ctrl-C send. The trainer finishes the step it is in, writes a checkpoint and exits with
:data:`STOPPED_STATUS`; a second signal acts at once, as the signal would without this."""

from __future__ import annotations

import os
import signal
import threading

STOPPED_STATUS = os.EX_TEMPFAIL  # 75
"""``mvdepth-train``'s exit status after a graceful stop: not 0, so that a scheduler does not
take the run for finished, and not 1, so that it is not taken for a crash ("try again later":
the same command resumes it)."""

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopSignals:
    """While entered, SIGTERM and SIGINT set :attr:`received` instead of ending the process;
    each restores its previous handler on arrival, so a second signal of the same kind acts as
    usual (SIGINT raises KeyboardInterrupt, SIGTERM ends the process). Handlers are installed
    only in the main thread (Python delivers signals there alone); elsewhere this does nothing.
    """

    def __init__(self, signals: tuple[signal.Signals, ...] = SIGNALS):
        self.signals = signals
        self.received: signal.Signals | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for number in self.signals:
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number: int, _frame) -> None:
        self.received = signal.Signals(number)
        signal.signal(number, self._previous.pop(number, signal.SIG_DFL))

    def __exit__(self, *exc) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous.clear()


def ignore_stop_signals(_worker_id: int = 0) -> None:
    """A data-loader worker's ``worker_init_fn``: SLURM and Ctrl-C signal every process, and a
    worker killed mid-batch would fail the main process's graceful stop; the main process ends
    its workers itself when it stops."""
    for number in SIGNALS:
        signal.signal(number, signal.SIG_IGN)
