"""Acting on SIGTERM / SIGINT without running anything in the signal handler.

A Python signal handler runs in the main thread between two bytecodes, wherever that thread is. One
that calls ``threading.Event.set()`` deadlocks when the main thread is inside that Event's
``wait()`` at a point where it holds the Event's lock (re-taking it after a timeout, leaving its
``with``), or inside a first handler's ``set()`` when a second signal comes: the lock is not
re-entrant. A service restarted by ``cabbage up`` gets two SIGTERMs at its stop, the launcher's and
the kernel's parent-death signal, and now and then hung there until it was killed. A handler that
logs can likewise hit a logging lock or a stream in the middle of a write.

:class:`SignalWatch` leaves the handler empty: the interpreter's own C-level handler writes each
signal's number to a pipe (``signal.set_wakeup_fd``), and a thread reads it and calls back. The
callback runs on that thread, where taking locks and logging are safe, and it runs even while the
main thread is blocked in native code (a Zenoh open, a socket), which a Python handler waits for.
"""
from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable, Iterable
from typing import Any, Self

log = logging.getLogger("cabbage.signals")

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _ignore(_signum, _frame) -> None:
    """The Python-level handler: nothing (the number reached the pipe before it runs)."""


class SignalWatch:
    """Call ``callback(signal_number)`` on a thread of its own for each of ``signals`` received.

    Use as a context manager from the main thread (Python sets handlers only there); leaving it puts
    the previous handlers and wake-up fd back. ``SignalWatch.stopping(event)`` is the common case:
    set ``event`` on SIGTERM or SIGINT.
    """

    def __init__(self, callback: Callable[[int], Any], signals: Iterable[int] = STOP_SIGNALS):
        self.callback = callback
        self.signals = tuple(int(s) for s in signals)
        self._old_handlers: dict[int, Any] = {}
        self._old_fd = -1
        self._fds: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None

    @classmethod
    def stopping(cls, event: threading.Event, signals: Iterable[int] = STOP_SIGNALS,
                 log: Callable[[int], Any] | None = None) -> SignalWatch:
        """A watch that sets ``event`` (after ``log(signum)``, if given) on each of ``signals``."""
        def on_signal(signum: int) -> None:
            if log is not None:
                log(signum)
            event.set()
        return cls(on_signal, signals)

    def __enter__(self) -> Self:
        if threading.current_thread() is not threading.main_thread():
            raise ValueError("SignalWatch: signal handlers can only be set from the main thread")
        r, w = os.pipe()
        os.set_blocking(w, False)  # set_wakeup_fd wants it so: a full pipe must not block the handler
        self._fds = (r, w)
        self._old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        for s in self.signals:
            self._old_handlers[s] = signal.signal(s, _ignore)
        self._thread = threading.Thread(target=self._read, args=(r,), name="signal-watch", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old_handlers.items():
            signal.signal(s, old)
        self._old_handlers.clear()
        signal.set_wakeup_fd(self._old_fd)
        if self._fds is not None:
            r, w = self._fds
            os.close(w)  # the reader sees the end of the pipe and returns
            if self._thread is not None:
                self._thread.join(1.0)
            os.close(r)
            self._fds = None

    def _read(self, r: int) -> None:
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return
            if self._old_fd >= 0:  # someone watched before us: they still hear of every signal
                try:
                    os.write(self._old_fd, data)
                except OSError:
                    pass
            for signum in data:
                if signum in self.signals:
                    try:
                        self.callback(signum)
                    except Exception:  # one failed callback must not leave later signals unheard
                        log.exception("signal %d: the callback failed", signum)
