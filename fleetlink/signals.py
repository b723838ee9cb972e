"""Stop signals: SIGINT, SIGTERM and SIGHUP ask a fleet process to stop, and nothing is
raised from the signal handler.

A handler that raises puts its exception into whatever code the main thread happens to be
running: a decoder's `except` around msgpack swallowed it, and the run went on with a
command missing from its record (issue 9). So the handler here only records the first
signal and wakes every `EventQueue` (fleetlink/session.py); the queue's `get`, the one place
a fleet process's main loop waits, raises `Terminated` at the loop's next wait, and the
process unwinds from there: its session closed, its children stopped, exit 128 + n.

Standard library only, so that the orchestrator can install it before its heavy imports.
"""

from __future__ import annotations

import signal
import threading
import weakref
from types import FrameType
from typing import Protocol

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Terminated(BaseException):
    """A stop signal arrived. Raised by the main loop's own wait (`StopRequest.check`),
    never by a handler; a BaseException, like KeyboardInterrupt, so that no
    `except Exception` can mistake it for a failure of the code it passes through."""

    def __init__(self, signum: int = signal.SIGTERM) -> None:
        self.signum = int(signum)
        super().__init__(self.name)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class Waker(Protocol):
    def wake(self) -> None: ...


class StopRequest:
    """The process's stop request: set by the first stop signal, then checked by its loops."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._wakers: weakref.WeakSet[Waker] = weakref.WeakSet()

    def install(self) -> None:
        """Handle SIGINT, SIGTERM and SIGHUP this way (main thread only; idempotent)."""
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in STOP_SIGNALS:
            signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.signum is None:  # the first one names the stop; a second changes nothing
            self.signum = signum
        for waker in list(self._wakers):
            waker.wake()

    def wake_on(self, waker: Waker) -> None:
        """`waker.wake()` is called when a stop signal arrives (held weakly)."""
        self._wakers.add(waker)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def check(self) -> None:
        """Raise Terminated here if a stop signal has arrived."""
        if self.signum is not None:
            raise Terminated(self.signum)

    def clear(self) -> None:
        """Forget a stop (tests that signal their own process)."""
        self.signum = None


# Signal handlers belong to the process, and so does the request they record.
stop = StopRequest()
