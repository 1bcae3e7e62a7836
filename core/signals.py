"""SIGINT (Ctrl-C) and SIGTERM held back around code that must not be cut short.

:func:`held` defers both signals for the length of a block and delivers them after it,
to the handlers that were installed before it.  Two things defer them, because either
alone leaks: the block's thread blocks them (``pthread_sigmask``: a thread started
inside inherits that, so its worker threads never take them), and Python's handlers are
swapped for ones that only record the signal (another thread of the process that does
not block them may still take one, and Python would then run the handler in the main
thread, in the middle of the block).  Leaving the block restores the handlers — which
also reinstalls their C-level entry, should C code in the block have reset it — and
raises the recorded signals again.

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
        if not deliver and mask is not None:
            _drain(pending)
        # handlers first, then the mask: what the mask held back goes to them directly;
        # each step runs even if a handler raises in the one before
        try:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        finally:
            try:
                if mask is not None:
                    signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            finally:
                for signum in pending if deliver else ():
                    signal.raise_signal(signum)


def _drain(pending: list[int]) -> None:
    """Take SIGINT/SIGTERM that the mask holds back out of the process's queue without
    running a handler (``sigpending`` tells which are there, so ``sigwait`` returns at
    once), recording them in ``pending``."""
    if not hasattr(signal, "sigpending"):
        return
    for signum in sorted(set(signal.sigpending()) & set(SIGNALS)):
        signal.sigwait({signum})
        if signum not in pending:
            pending.append(signum)
