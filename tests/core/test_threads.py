import os

import pytest

from tetraquads.core import threads


def test_over_chunks_covers_the_range_once_and_reraises():
    seen = []
    threads.over_chunks(45, 10, seen.append)
    assert sorted((p.start, p.stop) for p in seen) == [(0, 10), (10, 20), (20, 30), (30, 40), (40, 45)]

    def job(part):
        if part.start == 20:
            raise ValueError("chunk 20")

    with pytest.raises(ValueError, match="chunk 20"):
        threads.over_chunks(45, 10, job)


@pytest.mark.parametrize("value, expected", [("1", 1), ("0", None), ("", None), ("many", None), ("-3", None), ("64", None)])
def test_worker_count_follows_omp_num_threads_only_downwards(monkeypatch, value, expected):
    cores = min(os.cpu_count() or 1, threads.MAX_WORKERS)
    monkeypatch.setenv("OMP_NUM_THREADS", value)
    assert threads.worker_count() == (cores if expected is None else expected)
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert threads.worker_count() == cores


def test_over_chunks_in_order_consumes_in_slice_order_with_few_results_held(monkeypatch):
    """Jobs finishing out of order (the first chunks sleep longest) are still consumed
    in slice order, on the calling thread, with at most two results per thread held."""
    import threading
    import time

    monkeypatch.setattr(threads, "worker_count", lambda: 3)
    held, most, lock = [0], [0], threading.Lock()

    def job(part):
        time.sleep(0.002 * (12 - part.start // 5))
        with lock:
            held[0] += 1
            most[0] = max(most[0], held[0])
        return part.start, threading.get_ident()

    consumed = []

    def consume(result):
        with lock:
            held[0] -= 1
        consumed.append(result)

    threads.over_chunks_in_order(58, 5, job, consume)
    assert [start for start, _ in consumed] == list(range(0, 58, 5))
    assert len({ident for _, ident in consumed}) > 1  # the jobs ran on several threads
    assert most[0] <= 2 * 3

    def failing(part):
        if part.start == 25:
            raise ValueError("chunk 25")
        return part.start

    seen = []
    with pytest.raises(ValueError, match="chunk 25"):
        threads.over_chunks_in_order(58, 5, failing, seen.append)
    assert seen == list(range(0, 25, 5))
