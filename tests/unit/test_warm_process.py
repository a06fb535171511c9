"""The warm helper process: one call in a fork that imported its modules first; its failures are reported,
never lost or hung on."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from rap_model.warm_process import CallFailure, WarmProcess
from processes import alive


def test_the_call_runs_in_the_helper_and_the_helper_ends(tmp_path):
    helper = WarmProcess(["json", "rap_model.atomic_io"])
    pid = helper.pid
    assert pid is not None and pid != os.getpid()
    assert helper.call("rap_model.atomic_io:write_atomic", str(tmp_path / "out.txt"), "written by the helper") is None
    assert (tmp_path / "out.txt").read_text() == "written by the helper"
    assert not alive(pid)
    again = helper.call("rap_model.atomic_io:write_atomic", str(tmp_path / "again.txt"), "x")
    assert again == CallFailure(False, "the helper process has already run its call")
    assert not (tmp_path / "again.txt").exists()


def test_what_the_call_prints_does_not_garble_the_reply(capfd):
    assert WarmProcess([]).call("builtins:print", "a line that looks like a reply: {\"ok\": false}") is None
    assert "looks like a reply" in capfd.readouterr().out


def test_a_call_that_raises_is_reported_with_its_error():
    failure = WarmProcess(["json"]).call("json:loads", "not json")
    assert failure is not None and failure.raised
    assert failure.message.startswith("JSONDecodeError: Expecting value")


def test_a_helper_that_died_is_reported_not_waited_for(tmp_path):
    helper = WarmProcess(["json"])
    os.kill(helper.pid, signal.SIGKILL)
    failure = helper.call("rap_model.atomic_io:write_atomic", str(tmp_path / "out.txt"), "x")
    assert failure == CallFailure(False, "the helper process ended with exit status -9 before it replied")
    assert not (tmp_path / "out.txt").exists()


def test_a_helper_whose_imports_fail_is_reported(capfd):
    failure = WarmProcess(["no_such_module_for_the_helper"]).call("json:loads", "1")
    assert failure is not None and not failure.raised and "exit status 1" in failure.message
    assert "No module named 'no_such_module_for_the_helper'" in capfd.readouterr().err


def test_a_warm_up_runs_before_the_call(tmp_path, capfd):
    helper = WarmProcess(["matplotlib.figure"], warm_up="rap_model.warm_process:warm_up_matplotlib")
    assert helper.call("builtins:print", "after the warm-up") is None
    assert "after the warm-up" in capfd.readouterr().out


def test_close_ends_a_helper_that_was_not_called():
    helper = WarmProcess(["json"])
    pid = helper.pid
    helper.close()
    assert not alive(pid)
    helper.close()  # twice is harmless
    assert helper.call("json:loads", "1") == CallFailure(False, "the helper process was closed")


@pytest.mark.parametrize("how", ["exits", "is killed"])
def test_the_helper_ends_with_its_caller(how):
    # A caller that starts a helper and ends without calling or closing it (a crash, kill -9).
    code = ("import os, signal, sys\n"
            "from rap_model.warm_process import WarmProcess\n"
            "helper = WarmProcess(['json'])\n"
            "print(helper.pid, flush=True)\n"
            + ("os.kill(os.getpid(), signal.SIGKILL)\n" if how == "is killed" else "os._exit(0)\n"))
    caller = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                            env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    pid = int(json.loads(caller.stdout.split()[0]))
    deadline = time.monotonic() + 30
    while alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not alive(pid)


def test_a_helper_that_never_replies_is_killed_after_the_timeout():
    """A fork of a threaded process can deadlock; the caller then gives up instead of hanging."""
    helper = WarmProcess([], timeout_s=1.0)
    pid = helper.pid
    start = time.monotonic()
    failure = helper.call("time:sleep", 600)
    assert time.monotonic() - start < 30
    assert failure == CallFailure(False, "the helper process did not reply within 1 s (killed)")
    assert not alive(pid)
