"""Ctrl-C (SIGINT) and a scheduler's SIGTERM, turned into one clean stop of a long command.

    with StopRequests() as stop:          # the training loop: finish the step, checkpoint, then stop
        while ...:
            step()
            if stop.requested:
                ...

    with raise_on_signals():              # demos, rollout: unwind through the writers' cleanup
        generate()                        # -> Interrupted (a BaseException) on SIGINT or SIGTERM

Both restore the previous handlers on exit; outside the main thread (where Python cannot install signal
handlers) they do nothing. ``exit_code(signum)`` is the shell's 128 + signal number.
"""

from __future__ import annotations

import signal
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):
    """A long command was asked to stop by ``signum``. A BaseException, like KeyboardInterrupt, so that
    ``except Exception`` in library code does not swallow it while ``finally`` and ``with`` blocks run."""

    def __init__(self, signum: int, message: str = ""):
        super().__init__(message or f"interrupted by {signal.Signals(signum).name}")
        self.signum = signum


def exit_code(signum: int) -> int:
    """The exit status a shell reports for a command ended by ``signum`` (130 for SIGINT, 143 for SIGTERM)."""
    return 128 + int(signum)


class _Handlers:
    def __init__(self, handler):
        self._handler, self._previous = handler, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}


class StopRequests(_Handlers):
    """Records the first SIGINT/SIGTERM in ``signum`` instead of stopping; a second one stops at once
    (``Interrupted``), for a user who does not want to wait for the step and the checkpoint."""

    def __init__(self):
        super().__init__(self._record)
        self.signum: int | None = None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _record(self, signum, frame) -> None:
        if self.signum is not None:
            raise Interrupted(signum, f"interrupted again by {signal.Signals(signum).name}: stopped at once")
        self.signum = signum


_PENDING: list[int] = []  # signals raise_on_signals' handler raised, until its context exits


class _RaisingHandlers(_Handlers):
    """Handlers that raise ``Interrupted`` and remember the signal while the context is open."""

    def __init__(self):
        super().__init__(self._raise)

    @staticmethod
    def _raise(signum, frame):
        _PENDING.append(signum)
        raise Interrupted(signum)

    def __enter__(self):
        _PENDING.clear()
        return super().__enter__()

    def __exit__(self, *exc) -> None:
        _PENDING.clear()
        super().__exit__(*exc)


def raise_on_signals() -> _Handlers:
    """A context in which SIGINT and SIGTERM raise ``Interrupted`` where the program is. A signal that lands
    in a finalizer or a ``__del__`` has its exception swallowed by Python ("Exception ignored in ..."); it
    stays pending, and ``raise_if_interrupted()`` at the program's next safe point (a batch boundary) raises
    it again."""
    return _RaisingHandlers()


def raise_if_interrupted() -> None:
    """Raise ``Interrupted`` again for a signal whose first raise was swallowed (see ``raise_on_signals``)."""
    if _PENDING:
        raise Interrupted(_PENDING[0])
