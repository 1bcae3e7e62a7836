"""SIGINT (Ctrl-C) and SIGTERM held back around code that must not be cut short.

:func:`held` defers both signals for the length of a block and delivers them after it,
to the handlers that were installed before it.  Two things defer them, because either
alone leaks: the block's thread blocks them (``pthread_sigmask``: a thread started
inside inherits that, so its worker threads never take them), and Python's handlers are
swapped for ones that only record the signal (another thread of the process that does
not block them may still take one, and Python would then run the handler in the main
thread, in the middle of the block).  Leaving the block restores the handlers — which
also reinstalls their C-level entry, should C code in the block have reset it — and
raises the recorded signals again; a block that drops them lifts the mask while the
recording handlers are still in place, so nothing held back reaches the others.

Outside the main thread, and where the platform lacks signal masks, the block runs as
it is (there Python runs no handler in the block but the main thread's anyway).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

SIGNALS = tuple(s for s in (getattr(signal, "SIGINT", None), getattr(signal, "SIGTERM", None)) if s is not None)


@contextlib.contextmanager
def held(deliver: bool = True) -> Iterator[list[int]]:
    """Defer SIGINT/SIGTERM until the block is over (main thread only); yields the list
    of the signals that arrived in it.  With ``deliver=False`` they are dropped instead
    of raised again: for the last steps of a job, which a signal would only cut short
    after its results are in place."""
    if threading.current_thread() is not threading.main_thread():
        yield []
        return
    pending: list[int] = []

    def record(signum, frame) -> None:
        if signum not in pending:
            pending.append(signum)

    previous = {}
    for signum in SIGNALS:
        handler = signal.getsignal(signum)
        if handler is None or handler is signal.SIG_IGN:  # not Python's, or ignored: leave it
            continue
        previous[signum] = handler
        signal.signal(signum, record)
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS) if hasattr(signal, "pthread_sigmask") else None
    try:
        yield pending
    finally:
        if deliver:
            # handlers first, then the mask: what the mask held back goes to them
            # directly, and what was recorded is raised again; each step runs even if
            # a handler raises in the one before
            try:
                _restore(previous)
            finally:
                try:
                    _unmask(mask)
                finally:
                    for signum in pending:
                        signal.raise_signal(signum)
        else:
            # the mask first, while the recording handlers are still in place: lifting
            # it delivers what it held back to this thread, and ``pthread_sigmask`` runs
            # the Python handlers before it returns, so they only record
            try:
                _unmask(mask)
            finally:
                _restore(previous)


def _restore(previous: dict) -> None:
    for signum, handler in previous.items():
        signal.signal(signum, handler)


def _unmask(mask) -> None:
    """Set the thread's signal mask back to ``mask`` (None: it was never changed).
    Nothing here waits for a held-back signal (``sigwait``): a signal sent to the
    process is pending for every thread until one that does not block it takes it, and
    such a wait would then never return."""
    if mask is not None:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
