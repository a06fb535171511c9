"""A helper process that imports its modules while the caller works, then runs one call when asked.

Work at the end of a run that needs heavy imports of its own (matplotlib for the report's figures and
the loss plot) then costs the run only the call itself: the helper imported everything (and ran an
optional warm-up, e.g. a first figure that loads the fonts) in parallel with the run.

    helper = WarmProcess(["matplotlib.figure"], warm_up="rap_model.warm_process:warm_up_matplotlib")
    ...  # the run
    failure = helper.call("curate.report_figures:draw_report_figures", str(report_dir), str(root))
    if failure is not None:  # the helper died (failure.raised False) or the call raised: do it here instead
        ...

The helper is a fork of the caller, so what the caller has imported it has too, for free (a fresh
interpreter would import numpy, pandas, ... again: a second of CPU that a busy machine pays in wall
time). It only imports, draws and writes files: it never uses the caller's threads, its torch or its
OpenMP pools, and it leaves by os._exit, so none of the caller's exit handlers or buffers run twice.
It holds every file the caller had open when it started: start it before taking a lock.
Arguments and the reply are JSON over pipes. The helper ends when its call is done, when the caller
closes it, or when the caller ends (the request pipe closes); where os.fork is missing there is no
helper, and `call` says so (the caller then does the work itself).
"""

from __future__ import annotations

import importlib
import json
import os
import select
import signal
import sys
import time
import traceback
import weakref
from typing import NamedTuple


class CallFailure(NamedTuple):
    raised: bool  # the call raised (else the helper died, or never started, before it replied)
    message: str


def _function(target: str):
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _serve(modules: list[str], warm_up: str | None, requests: int, replies: int) -> None:
    """The helper's side: imports, warm-up, then one request, its reply."""
    # Signals are the caller's (Ctrl-C, SLURM's preemption signal to every process of the job, train's
    # stop handlers inherited with the fork): the helper ends when the caller does, as its requests close.
    for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGUSR1", "SIGUSR2"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    for module in modules:
        importlib.import_module(module)
    if warm_up:
        _function(warm_up)()
    with os.fdopen(requests, "r") as handle:
        line = handle.readline()
    if not line:  # the caller ended or closed without a call
        return
    request = json.loads(line)
    try:
        _function(request["target"])(*request["args"])
    except Exception as error:  # reported to the caller, which does the work itself and sees it there
        answer = {"ok": False, "error": f"{type(error).__name__}: {error}"}
    else:
        answer = {"ok": True}
    with os.fdopen(replies, "w") as handle:
        handle.write(json.dumps(answer) + "\n")


def warm_up_matplotlib() -> None:
    """A warm-up for helpers that draw: a first figure with text, drawn to memory, loads the fonts and
    the Agg renderer, which the first real figure would otherwise pay for."""
    import io

    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 2), layout="constrained")
    ax = fig.add_subplot()
    ax.plot([0, 1], [0, 1], label="warm-up")
    ax.set_title("warm-up")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png", dpi=50)


def _exit_status(status: int) -> int:
    """As subprocess reports it: the exit code, or minus the signal that ended the process."""
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


class _Helper:
    def __init__(self, pid: int, requests: int, replies: int):
        self.pid, self.requests, self.replies = pid, requests, replies
        self.returncode: int | None = None

    def end(self, kill: bool) -> None:
        if self.returncode is None:
            if kill:
                try:
                    os.kill(self.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            self.returncode = _exit_status(os.waitpid(self.pid, 0)[1])
        for fd in (self.requests, self.replies):
            if fd is not None:
                os.close(fd)
        self.requests = self.replies = None


def _end_forgotten(helper: _Helper) -> None:
    helper.end(kill=True)


class WarmProcess:
    """A fork of this process importing `modules` (then running `warm_up`, a `module:function`) from its
    start, for one call later (`call`, or `send` then `wait`). `threads`: its OMP_NUM_THREADS;
    `timeout_s`: how long `wait` waits for the reply."""

    def __init__(self, modules: list[str], warm_up: str | None = None, threads: int = 1, timeout_s: float = 300.0):
        self.timeout_s = float(timeout_s)  # `wait` gives up (and kills the helper) after this long
        self._helper: _Helper | None = None
        self._failure: CallFailure | None = None  # a call that could not be sent
        if not hasattr(os, "fork"):
            self._unavailable = "the helper process did not start (no os.fork here)"
            return
        requests_read, requests_write = os.pipe()
        replies_read, replies_write = os.pipe()
        sys.stdout.flush()
        sys.stderr.flush()
        try:
            pid = os.fork()
        except OSError as error:  # no process to be had: the caller does the work itself
            for fd in (requests_read, requests_write, replies_read, replies_write):
                os.close(fd)
            self._unavailable = f"the helper process did not start ({error})"
            return
        if pid == 0:  # the helper: never returns into the caller's code
            code = 0
            try:
                os.close(requests_write)
                os.close(replies_read)
                os.environ["OMP_NUM_THREADS"] = str(threads)
                _serve(list(modules), warm_up, requests_read, replies_write)
            except BaseException:
                traceback.print_exc()
                code = 1
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        os.close(requests_read)
        os.close(replies_write)
        self._helper = _Helper(pid, requests_write, replies_read)
        # A helper whose caller forgot it (a failed run in a long-lived process) ends with this object.
        weakref.finalize(self, _end_forgotten, self._helper)

    @property
    def pid(self) -> int | None:
        return None if self._helper is None else self._helper.pid

    def call(self, target: str, *args) -> CallFailure | None:
        """Run `module:function`(*args) in the helper and wait for it: send, then wait."""
        self.send(target, *args)
        return self.wait()

    def send(self, target: str, *args) -> None:
        """Ask the helper to run `module:function`(*args), without waiting; `wait` gives the outcome.
        A helper runs one call."""
        helper = self._helper
        if helper is None:
            self._failure = CallFailure(False, self._unavailable)
            return
        try:
            os.write(helper.requests, (json.dumps({"target": target, "args": list(args)}) + "\n").encode())
        except OSError:  # a broken pipe: it had died (wait finds no reply)
            pass
        os.close(helper.requests)
        helper.requests = None

    def wait(self) -> CallFailure | None:
        """The outcome of the call sent: None when it ran, else what went wrong (the helper had died, or
        the call raised)."""
        helper = self._helper
        if helper is None:
            return self._failure or CallFailure(False, self._unavailable)
        if helper.requests is not None:
            raise RuntimeError("WarmProcess.wait before send: the helper would wait for its call forever")
        self._helper, self._unavailable = None, "the helper process has already run its call"
        chunks, deadline = [], time.monotonic() + self.timeout_s
        while (left := deadline - time.monotonic()) > 0 and select.select([helper.replies], [], [], left)[0]:
            chunk = os.read(helper.replies, 65536)
            if not chunk:
                break
            chunks.append(chunk)
        else:  # a fork of a threaded caller can deadlock (a lock held by one of its threads): never wait forever
            helper.end(kill=True)
            return CallFailure(False, f"the helper process did not reply within {self.timeout_s:g} s (killed)")
        helper.end(kill=False)
        line = b"".join(chunks).decode(errors="replace")
        if not line:
            return CallFailure(False, f"the helper process ended with exit status {helper.returncode} before it replied")
        try:
            answer = json.loads(line)
        except ValueError:
            return CallFailure(False, f"the helper process replied {line[:200]!r}")
        return None if answer["ok"] else CallFailure(True, answer["error"])

    def close(self) -> None:
        """End the helper if it has not run its call (a failed run)."""
        if self._helper is not None:
            self._helper.end(kill=True)
            self._helper, self._unavailable = None, "the helper process was closed"

    def __enter__(self) -> WarmProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
