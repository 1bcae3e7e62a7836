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
