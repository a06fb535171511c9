"""Process group set-up from the launcher's environment, collectives the loop needs, and stop signals.

Launchers (checked in this order):
- torchrun (or any env:// launcher): RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT.
- srun, one task per GPU: SLURM_PROCID (rank), SLURM_STEP_NUM_TASKS (world size), SLURM_LOCALID
  (local rank); MASTER_ADDR defaults to the first host of SLURM_STEP_NODELIST (else
  SLURM_JOB_NODELIST) and MASTER_PORT to 20000 + SLURM_JOB_ID mod 20000, unless set. Only an srun
  step sets SLURM_STEP_NUM_TASKS: a rap-train started in the batch shell itself runs as one process.
- otherwise one process.
The group uses NCCL on CUDA and gloo on CPU, rendezvous env://. On CUDA each process takes the GPU of
its local rank, or GPU 0 when the launcher gives every task one visible GPU.

Stop signals (`StopSignals`): SIGUSR1 (SLURM's warning before the time limit, `sbatch --signal`) and
SIGTERM (scancel, preemption) only set a flag; the loop agrees on it at the next step boundary. A
timer armed by the first signal ends the process with EXIT_FORCED should the clean exit hang (a
collective whose peer died or froze). The timer is armed by a watcher thread, not by the Python signal
handler: that handler runs only when the main thread is between bytecodes, never while it is blocked
inside a collective. Python's C-level handler writes the signal's number to a wakeup pipe
(`signal.set_wakeup_fd`) from whichever thread the kernel interrupts, and the watcher, blocked reading
that pipe, sets the flag and arms the timer at once. `requeue_slurm_job` puts the job back in the queue
(`scontrol requeue`).

The process group's own timeout (`init_distributed(timeout=...)`, the config key
`loop.process_group_timeout_s`, default 300 s) ends a collective that waits for a peer that never comes
even without a signal.
"""

from __future__ import annotations

import datetime
import os
import re
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from typing import Literal, Mapping

import torch
import torch.distributed as dist

EXIT_PREEMPTED = 75  # stopped by a signal after writing a checkpoint (EX_TEMPFAIL: run again to continue)
EXIT_FORCED = 76  # the forced-exit timer fired: the clean exit hung; resume from the last checkpoint
PROCESS_GROUP_TIMEOUT_S = 300.0  # a collective that waits longer for a peer fails (torch's default is 30 min)

Device = Literal["auto", "cpu", "cuda"]  # auto: CUDA when available
STOP_SIGNALS = {signal.SIGTERM: 1, signal.SIGUSR1: 2}  # signal -> code; the highest one received counts
STOP_SIGNAL_NAMES = {0: None, 1: "SIGTERM", 2: "SIGUSR1"}


class LaunchError(RuntimeError):
    """The launcher's environment is inconsistent (a one-line message naming the variable)."""


@dataclass(frozen=True)
class Launch:
    """Where this process sits in the job, as the launcher's environment says."""

    launcher: str  # "single", "torchrun" or "slurm"
    rank: int
    world_size: int
    local_rank: int
    master_addr: str | None
    master_port: int | None


def detect_launch(environ: Mapping[str, str] = os.environ) -> Launch:
    """The launch this process belongs to (see the module docstring for the variables read)."""
    if "RANK" in environ and "WORLD_SIZE" in environ:
        rank, world = _int_env(environ, "RANK"), _int_env(environ, "WORLD_SIZE")
        local = _int_env(environ, "LOCAL_RANK") if "LOCAL_RANK" in environ else rank
        addr = environ.get("MASTER_ADDR")
        port = _int_env(environ, "MASTER_PORT") if "MASTER_PORT" in environ else None
        if world > 1 and (addr is None or port is None):
            raise LaunchError("RANK and WORLD_SIZE are set but MASTER_ADDR or MASTER_PORT is not (use torchrun)")
        return _checked(Launch("torchrun", rank, world, local, addr, port))
    if "SLURM_STEP_NUM_TASKS" in environ and "SLURM_PROCID" in environ:
        world = _int_env(environ, "SLURM_STEP_NUM_TASKS")
        nodelist = environ.get("SLURM_STEP_NODELIST") or environ.get("SLURM_JOB_NODELIST") or "localhost"
        addr = environ.get("MASTER_ADDR") or first_host(nodelist)
        if "MASTER_PORT" in environ:
            port = _int_env(environ, "MASTER_PORT")
        else:
            port = 20000 + _int_env(environ, "SLURM_JOB_ID") % 20000 if "SLURM_JOB_ID" in environ else 29500
        return _checked(Launch("slurm", _int_env(environ, "SLURM_PROCID"), world,
                               _int_env(environ, "SLURM_LOCALID") if "SLURM_LOCALID" in environ else 0, addr, port))
    return Launch("single", 0, 1, 0, None, None)


def _int_env(environ: Mapping[str, str], name: str) -> int:
    try:
        return int(environ[name])
    except ValueError:
        raise LaunchError(f"environment variable {name}={environ[name]!r} is not an integer") from None


def _checked(launch: Launch) -> Launch:
    if launch.world_size < 1 or not 0 <= launch.rank < launch.world_size or launch.local_rank < 0:
        raise LaunchError(f"{launch.launcher} environment gives rank {launch.rank} of world size "
                           f"{launch.world_size} (local rank {launch.local_rank})")
    return launch


def first_host(nodelist: str) -> str:
    """The first host of a SLURM node list: "gpu[003-005,9],cpu1" -> "gpu003"."""
    depth, end = 0, len(nodelist)
    for i, char in enumerate(nodelist):  # the first entry ends at the first comma outside brackets
        depth += (char == "[") - (char == "]")
        if char == "," and depth == 0:
            end = i
            break
    entry = nodelist[:end].strip()
    if not entry:
        raise LaunchError(f"cannot read a host from the SLURM node list {nodelist!r}")
    return re.sub(r"\[([^\]]*)\]", lambda match: re.split(r"[,-]", match.group(1))[0], entry)


@dataclass
class Distributed:
    """This process's rank, world and device, and the few collectives the loop uses."""

    launch: Launch
    device: torch.device

    @property
    def rank(self) -> int:
        return self.launch.rank

    @property
    def world_size(self) -> int:
        return self.launch.world_size

    @property
    def is_main(self) -> bool:
        return self.launch.rank == 0

    @property
    def enabled(self) -> bool:
        return self.launch.world_size > 1

    def all_reduce(self, values: list[float]) -> list[float]:
        """Element-wise sum of `values` over ranks (float64)."""
        tensor = torch.tensor(values, dtype=torch.float64, device=self.device)
        if self.enabled:
            dist.all_reduce(tensor)
        return tensor.tolist()

    def all_gather_object(self, value) -> list:
        if not self.enabled:
            return [value]
        gathered = [None] * self.world_size
        dist.all_gather_object(gathered, value)
        return gathered

    def broadcast_object(self, value, src: int = 0):
        if not self.enabled:
            return value
        box = [value]
        dist.broadcast_object_list(box, src=src)
        return box[0]

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


def init_distributed(device: Device = "auto", environ: Mapping[str, str] = os.environ,
                     timeout: datetime.timedelta = datetime.timedelta(seconds=PROCESS_GROUP_TIMEOUT_S)) -> Distributed:
    """Join the process group of this launch (none for a single process) on `device` (auto|cpu|cuda)."""
    launch = detect_launch(environ)
    if device == "cuda" and not torch.cuda.is_available():
        raise LaunchError("device cuda was asked for but CUDA is not available")
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if use_cuda:
        count = torch.cuda.device_count()
        index = 0 if count == 1 else launch.local_rank
        if index >= count:
            raise LaunchError(f"local rank {launch.local_rank} has no GPU: {count} visible")
        torch.cuda.set_device(index)
        torch_device = torch.device("cuda", index)
    else:
        torch_device = torch.device("cpu")
    if launch.world_size > 1 and not dist.is_initialized():
        os.environ["MASTER_ADDR"] = launch.master_addr
        os.environ["MASTER_PORT"] = str(launch.master_port)
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://", rank=launch.rank,
                                world_size=launch.world_size, timeout=timeout,
                                device_id=torch_device if use_cuda else None)
    return Distributed(launch=launch, device=torch_device)


# --------------------------------------------------------------------------------------------------
# Stop signals and requeueing


class StopSignals:
    """SIGUSR1 / SIGTERM set `code` (see STOP_SIGNALS); the first one arms the forced-exit timer, from a
    watcher thread, so that it is armed even while the main thread is blocked in a collective.

    Use as a context manager around the loop (in the main thread): the previous handlers and wakeup fd
    come back on exit, the watcher stops and the timer is cancelled.
    """

    def __init__(self, exit_timeout_s: float):
        self.exit_timeout_s = exit_timeout_s
        self.code = 0
        self._timer: threading.Timer | None = None
        self._previous: dict = {}
        self._lock = threading.RLock()  # the handler may interrupt the main thread inside __exit__
        self._pipe: tuple[int, int] | None = None
        self._previous_wakeup = -1
        self._watcher: threading.Thread | None = None

    def __enter__(self) -> "StopSignals":
        for signum in STOP_SIGNALS:
            self._previous[signum] = signal.signal(signum, self._handle)
        read_end, write_end = os.pipe()
        os.set_blocking(write_end, False)
        self._pipe = (read_end, write_end)
        self._previous_wakeup = signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
        self._watcher = threading.Thread(target=self._watch, name="rap-stop-signals", daemon=True)
        self._watcher.start()
        return self

    def __exit__(self, *exc) -> None:
        # After a stop under SLURM, the requeue that rank 0 asks for makes SLURM send SIGTERM to every
        # task while it is already exiting cleanly: keep ignoring the stop signals then, so that all
        # ranks end with EXIT_PREEMPTED instead of being killed on the way out.
        ignore = bool(self.code) and "SLURM_JOB_ID" in os.environ
        for signum, handler in self._previous.items():
            signal.signal(signum, signal.SIG_IGN if ignore else handler)
        self._previous = {}
        if self._pipe is not None:
            signal.set_wakeup_fd(self._previous_wakeup)
            read_end, write_end = self._pipe
            os.write(write_end, b"\0")  # 0 is no signal: the watcher's cue to end
            self._watcher.join(timeout=5)
            os.close(read_end)
            os.close(write_end)
            self._pipe = self._watcher = None
        with self._lock:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

    @property
    def signal_name(self) -> str | None:
        return STOP_SIGNAL_NAMES[self.code]

    def _watch(self) -> None:
        read_end = self._pipe[0]
        while True:
            try:
                data = os.read(read_end, 64)
            except OSError:
                return
            for signum in data:
                if signum == 0:
                    return
                if signum in STOP_SIGNALS:
                    self._stop(signum)
            if not data:
                return

    def _handle(self, signum, frame) -> None:
        # Runs between two bytecodes of the main thread (the watcher has usually seen it already).
        self._stop(signum)

    def _stop(self, signum: int) -> None:
        with self._lock:
            self.code = max(self.code, STOP_SIGNALS[signum])
            if self._timer is None:
                self._timer = threading.Timer(self.exit_timeout_s, _force_exit,
                                              args=(signal.Signals(signum).name, self.exit_timeout_s))
                self._timer.daemon = True
                self._timer.start()


def _force_exit(signal_name: str, timeout_s: float) -> None:
    print(f"rap-train: still running {timeout_s:g} s after {signal_name}; forcing exit {EXIT_FORCED} "
          "(resume from the last checkpoint)", file=sys.stderr, flush=True)
    os._exit(EXIT_FORCED)


def requeue_slurm_job(environ: Mapping[str, str] = os.environ) -> bool:
    """`scontrol requeue $SLURM_JOB_ID`; False (with a warning) outside SLURM or when it fails."""
    job = environ.get("SLURM_JOB_ID")
    if job is None:
        return False
    try:
        result = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as error:
        print(f"rap-train: warning: scontrol requeue {job} failed: {error}", file=sys.stderr, flush=True)
        return False
    if result.returncode != 0:
        print(f"rap-train: warning: scontrol requeue {job} exited {result.returncode}: "
              f"{result.stderr.strip() or result.stdout.strip()}", file=sys.stderr, flush=True)
        return False
    return True
