"""How many threads the numerical core runs its chunked work on, and running it.

numpy's batched products and reductions and scipy's sparse products release the GIL,
so consecutive slices of a long array can be processed on a few threads.  The count is
the machine's cores (at most 8), or ``OMP_NUM_THREADS`` where that is set lower — the
sidebar's build child runs with one thread fewer than the cores, so the viewport keeps
one.
"""

from __future__ import annotations

import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

#: The most threads any chunked job runs on.
MAX_WORKERS = 8


def worker_count() -> int:
    """Threads for chunked work: the cores, at most ``MAX_WORKERS``, at most
    ``OMP_NUM_THREADS`` where that is a positive integer."""
    n = min(os.cpu_count() or 1, MAX_WORKERS)
    try:
        limit = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        limit = 0
    return max(1, min(n, limit) if limit > 0 else n)


def over_chunks(n: int, chunk: int, job: Callable[[slice], None]) -> None:
    """Run ``job(part)`` on the consecutive slices of range(n) of ``chunk`` items, on up
    to :func:`worker_count` threads when there are several.  The jobs write disjoint
    slices; a job's exception is re-raised."""
    over_chunks_in_order(n, chunk, job, lambda _: None)


def over_chunks_in_order(n: int, chunk: int, job: Callable[[slice], Any], consume: Callable[[Any], None]) -> None:
    """Run ``job(part)`` on the consecutive slices of range(n) of ``chunk`` items on up to
    :func:`worker_count` threads, and ``consume`` each result in the slices' order on
    the calling thread.  Whatever the threads' timing, consume sees what a sequential
    run gives, in its order (a sum accumulated by ``consume`` is the same to the last
    bit); at most two results per thread are held at once, so memory stays that of a
    few chunks.  A job's exception is re-raised."""
    parts = [slice(s, min(s + chunk, n)) for s in range(0, n, max(int(chunk), 1))]
    workers = min(len(parts), worker_count())
    if workers <= 1:
        for part in parts:
            consume(job(part))
        return
    with ThreadPoolExecutor(workers) as pool:
        pending: deque = deque()
        for part in parts:
            pending.append(pool.submit(job, part))
            if len(pending) >= 2 * workers:
                consume(pending.popleft().result())
        while pending:
            consume(pending.popleft().result())
