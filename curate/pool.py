"""The process pool every per-keyframe and per-sample task runs in: results in task order, so output is
independent of the number of workers; in-process with one worker (nothing to start, easy to debug)."""

from __future__ import annotations

import multiprocessing as mp
from typing import Callable, Iterable, Iterator

from tqdm import tqdm

from .tasks import init_worker


class TaskPool:
    def __init__(self, workers: int, threads_per_worker: int, progress: bool):
        self.workers = workers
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

    def _results(self, fn: Callable, tasks: list) -> Iterable:
        if self.workers <= 1:
            if not self._in_process_ready:
                init_worker(self.threads_per_worker)
                self._in_process_ready = True
            return map(fn, tasks)
        if self._pool is None:
            # forkserver: workers start clean (no inherited open3d threads), cheaper than spawn.
            # The forkserver and the workers die with this process (curate.parent_death).
            context = mp.get_context("forkserver")
            context.set_forkserver_preload(["__main__", "curate._forkserver_preload"])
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
