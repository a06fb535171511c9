"""A helper process that imports its modules while the caller works, then runs one call when asked.

Work at the end of a run that needs heavy imports of its own (matplotlib for the report's figures and
the loss plot) then costs the run only the call itself: the child imported everything (and ran an
optional warm-up, e.g. a first figure that loads the fonts) in parallel with the run.

    helper = WarmProcess(["matplotlib.figure", "curate.report_figures"],
                         warm_up="rap_model.warm_process:warm_up_matplotlib")
    ...  # the run
    failure = helper.call("curate.report_figures:draw_report_figures", str(report_dir), str(root))
    if failure is not None:  # the helper died (failure.raised False) or the call raised: do it here instead
        ...

Arguments and the reply are JSON. The child runs with the caller's sys.path and working directory; it
ends when its call is done, when the caller closes it, or when the caller ends (its stdin closes).
"""

from __future__ import annotations

import importlib
import json
import os
import signal
import subprocess
import sys
import weakref
from typing import NamedTuple

_BOOT = ("import json, sys; sys.path[:] = json.loads(sys.argv[1]); "
         "from rap_model.warm_process import serve; serve(json.loads(sys.argv[2]), sys.argv[3] or None)")


class CallFailure(NamedTuple):
    raised: bool  # the call raised (else the helper died, or never started, before it replied)
    message: str


def _function(target: str):
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def serve(modules: list[str], warm_up: str | None) -> None:
    """The child's side: imports, warm-up, then one request from stdin, its reply on the original stdout
    (anything the call prints goes to stderr, so it cannot garble the reply)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's: its end closes our stdin
    reply = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    for module in modules:
        importlib.import_module(module)
    if warm_up:
        _function(warm_up)()
    line = sys.stdin.readline()
    if not line:  # the caller ended or closed without a call
        return
    request = json.loads(line)
    try:
        _function(request["target"])(*request["args"])
    except Exception as error:  # reported to the caller, which does the work itself and sees it there
        answer = {"ok": False, "error": f"{type(error).__name__}: {error}"}
    else:
        answer = {"ok": True}
    reply.write(json.dumps(answer) + "\n")
    reply.flush()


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


def _end(process: subprocess.Popen) -> None:
    if process.returncode is None:
        process.kill()
        process.wait()
    for pipe in (process.stdin, process.stdout):
        pipe.close()


class WarmProcess:
    """A child Python process importing `modules` (then running `warm_up`, a `module:function`) from its
    start, for one call later (`call`, or `send` then `wait`). `threads`: its OMP_NUM_THREADS."""

    def __init__(self, modules: list[str], warm_up: str | None = None, threads: int = 1):
        self._failure: CallFailure | None = None  # a call that could not be sent
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", _BOOT, json.dumps(sys.path), json.dumps(list(modules)), warm_up or ""],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True)
        except OSError as error:  # no process to be had (fork failed): the caller does the work itself
            self._process, self._unavailable = None, f"the helper process did not start ({error})"
        else:  # a helper whose caller forgot it (a failed run in a long-lived process) ends with this object
            weakref.finalize(self, _end, self._process)

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    def call(self, target: str, *args) -> CallFailure | None:
        """Run `module:function`(*args) in the helper and wait for it: send, then wait."""
        self.send(target, *args)
        return self.wait()

    def send(self, target: str, *args) -> None:
        """Ask the helper to run `module:function`(*args), without waiting (several helpers then work at
        once); `wait` gives the outcome. A helper runs one call."""
        if self._process is None:
            self._failure = CallFailure(False, self._unavailable)
            return
        try:
            self._process.stdin.write(json.dumps({"target": target, "args": list(args)}) + "\n")
            self._process.stdin.close()
        except OSError:  # a broken pipe: it had died (wait finds no reply); the pipe is closed all the same
            pass

    def wait(self) -> CallFailure | None:
        """The outcome of the call sent: None when it ran, else what went wrong (the helper had died, or
        the call raised)."""
        if self._process is None:
            return self._failure or CallFailure(False, self._unavailable)
        if not self._process.stdin.closed:
            raise RuntimeError("WarmProcess.wait before send: the helper would wait for its call forever")
        process, self._process, self._unavailable = self._process, None, "the helper process has already run its call"
        line = process.stdout.read()
        process.wait()
        process.stdout.close()
        if not line:
            return CallFailure(False, f"the helper process ended with exit status {process.returncode} before it replied")
        try:
            answer = json.loads(line)
        except ValueError:
            return CallFailure(False, f"the helper process replied {line[:200]!r}")
        return None if answer["ok"] else CallFailure(True, answer["error"])

    def close(self) -> None:
        """End the helper if it has not run its call (a failed run)."""
        if self._process is not None:
            _end(self._process)
            self._process, self._unavailable = None, "the helper process was closed"

    def __enter__(self) -> WarmProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
