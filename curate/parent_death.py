"""Pool processes die with the curate process, however it dies (kill -9 included).

Linux's parent-death signal (prctl(PR_SET_PDEATHSIG, SIGKILL), through ctypes) kills a process when its
parent ends. The pool's workers are children of multiprocessing's forkserver, which is a child of curate,
so each link sets it: the forkserver when it imports curate._forkserver_preload (the pool names it in
the forkserver's preload list), and each worker right after the forkserver forks it (an at-fork hook),
before it imports anything. Elsewhere than Linux it does nothing.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int | None = None) -> None:
    """SIGKILL this process when its parent ends (and at once if it already has: `parent`, the pid
    it should have, else the current one)."""
    if not sys.platform.startswith("linux"):
        return
    parent = os.getppid() if parent is None else parent
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent ended before the signal was armed
        os.kill(os.getpid(), signal.SIGKILL)


def arm_in_forkserver() -> None:
    """In the forkserver: die with curate, and have every child it forks (the pool's workers) die with
    it, armed right after the fork, before the worker imports anything."""
    die_with_parent()
    server = os.getpid()
    os.register_at_fork(after_in_child=lambda: die_with_parent(server))
