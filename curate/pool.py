"""The process pool every per-keyframe and per-sample task runs in: results in task order, so output is
independent of the number of workers; in-process with one worker (nothing to start, easy to debug).

With workers "auto" the tasks start in this process, and a pool of all cores takes over only once the
work still to do, at the pace measured so far, would outlast the pool's start-up (a forkserver and each
worker's imports of open3d and the sources): a job that a pool cannot speed up never pays for one."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
import time
from typing import Callable, Iterable, Iterator

from tqdm import tqdm

from .tasks import init_worker

# Seconds a pool costs before its first result: forkserver start, then each worker importing open3d,
# scipy and the sources, two workers sharing the 2-core development machine (bench/curate.py measures
# the whole-run effect: `--workers 2` against `--workers 1` on the KITTI test frames).
POOL_START_SECONDS = 3.0

# What every worker imports, imported once in the forkserver that forks them instead of once per worker:
# the tasks (sources, stages), open3d (init_worker), and of the descriptors those this process has
# built (the pipeline builds the run's before any pool starts), so torch only for a learned one.
WORKER_MODULES = ("curate.tasks", "open3d")
DESCRIPTOR_MODULES = ("rap_model.features.fpfh", "rap_model.features.minispinnet")


def forkserver_preload() -> list[str]:
    built = [name for name in DESCRIPTOR_MODULES if name in sys.modules]
    return ["__main__", "curate._forkserver_preload", *WORKER_MODULES, *built]


@contextlib.contextmanager
def environment(name: str, value: str):
    """os.environ[name] = value inside the block, the previous value (or none) after it."""
    previous = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = previous


def auto_workers() -> int:
    """The pool size "auto" grows to: every core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class TaskPool:
    def __init__(self, workers: int | str, threads_per_worker: int, progress: bool):
        self.auto = workers == "auto"
        self.workers = auto_workers() if self.auto else int(workers)
        self.threads_per_worker = threads_per_worker
        self.progress = progress
        self._pool = None
        self._in_process_ready = False

    def map(self, fn: Callable, tasks: list, desc: str) -> Iterator:
        """fn over tasks, results in task order."""
        bar = tqdm(total=len(tasks), desc=desc, unit="it", disable=not self.progress, leave=False)
        try:
            for result in self._results(fn, tasks):
                yield result
                bar.update()
        finally:
            bar.close()

    def _in_process(self, fn: Callable, tasks: Iterable) -> Iterator:
        if not self._in_process_ready:
            init_worker(self.threads_per_worker)
            self._in_process_ready = True
        return map(fn, tasks)

    def _results(self, fn: Callable, tasks: list) -> Iterable:
        if self.workers <= 1:
            return self._in_process(fn, tasks)
        if self.auto and self._pool is None:
            return self._measured(fn, tasks)
        return self._pooled(fn, tasks)

    def _measured(self, fn: Callable, tasks: list) -> Iterator:
        """Tasks in this process until the rest, at the pace so far, is worth a pool; then the pool."""
        results = self._in_process(fn, tasks)  # this process's one-off initialisation is not the tasks' pace
        start = time.perf_counter()
        for done, result in enumerate(results, start=1):
            yield result
            left = len(tasks) - done
            per_task = (time.perf_counter() - start) / done
            if left and per_task * left * (1 - 1 / self.workers) > POOL_START_SECONDS:
                yield from self._pooled(fn, tasks[done:])
                return

    def _pooled(self, fn: Callable, tasks: list) -> Iterable:
        if self._pool is None:
            # forkserver: workers start clean (no inherited open3d or torch threads: the forkserver only
            # imports, it never computes), cheaper than spawn. The forkserver and the workers die with
            # this process (curate.parent_death).
            context = mp.get_context("forkserver")
            context.set_forkserver_preload(forkserver_preload())
            # The forkserver loads OpenMP (open3d, torch) before init_worker runs, and OpenMP reads its
            # thread count from the environment once, at load: the forkserver, started by the pool's
            # first worker, inherits this one. Only for that start: this process's environment is left as it was.
            with environment("OMP_NUM_THREADS", str(self.threads_per_worker)):
                self._pool = context.Pool(self.workers, initializer=init_worker, initargs=(self.threads_per_worker,))
        return self._pool.imap(fn, tasks, chunksize=1)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def terminate(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
