"""TaskPool with workers "auto": short jobs stay in this process, long ones move to a pool, results in
task order either way."""

import pytest

from curate import pool as pool_module
from curate.pool import TaskPool


def test_auto_keeps_a_short_job_in_process():
    tasks = list(range(-20, 20))
    pool = TaskPool("auto", 1, progress=False)
    assert pool.workers >= 1
    assert list(pool.map(abs, tasks, "t")) == [abs(t) for t in tasks]
    assert pool._pool is None  # microseconds of work never repay a pool's start
    pool.close()


def test_auto_hands_a_long_job_to_a_pool_in_task_order(monkeypatch):
    monkeypatch.setattr(pool_module, "auto_workers", lambda: 2)
    monkeypatch.setattr(pool_module, "POOL_START_SECONDS", -1.0)  # any work left repays it
    tasks = list(range(-30, 30))
    pool = TaskPool("auto", 1, progress=False)
    try:
        assert list(pool.map(abs, tasks, "t")) == [abs(t) for t in tasks]
        assert pool._pool is not None
        # The next map goes straight to the running pool.
        assert list(pool.map(abs, tasks[:5], "t")) == [abs(t) for t in tasks[:5]]
    finally:
        pool.close()


@pytest.mark.parametrize("workers", [1, 3])
def test_a_fixed_worker_count_is_kept(workers):
    pool = TaskPool(workers, 1, progress=False)
    assert pool.workers == workers and not pool.auto
    pool.close()
