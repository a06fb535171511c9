"""slurm/: the batch scripts against a real one-node SLURM, and `curate merge`.

The cluster is ../shared/tools/local-slurm.sh (munge + slurmctld + slurmd as root, Debian's slurm-wlm).
The SLURM tests skip, with the reason, only where SLURM cannot be installed or started; the daemons
this module started are stopped at its end, and every job it submitted is cancelled.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from curate.archive import SampleReader, ShardWriter, encode_sample, read_manifest, sample_row, write_manifest
from curate.archive.merge import merge_main
from curate.errors import CurationError
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel

REPO = Path(__file__).resolve().parents[2]
SLURM_DIR = Path(os.environ.get("SLURM_LOCAL_DIR", "/tmp/slurm-local"))
DAEMON_PID_FILES = {  # stopped in this order
    "slurmd": SLURM_DIR / "run" / "slurmd.pid",
    "slurmctld": SLURM_DIR / "run" / "slurmctld.pid",
    "munged": Path("/run/munge/munged.pid"),
}
SLURM_BINARIES = ("sbatch", "scontrol", "scancel", "srun", "sinfo", "slurmctld", "slurmd", "munged")
FINISHED_STATES = {"COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY", "BOOT_FAIL",
                   "DEADLINE", "PREEMPTED"}
FAST_CURATION = ["--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5"]


# --- `curate merge` (no SLURM) -------------------------------------------------------------------


def write_task(task_dir: Path, sequence: str, n_samples: int) -> list[str]:
    """A task folder as one array task leaves it: shards, manifest, run info; returns the keys."""
    prefix = f"synthetic-{sequence}-scan"
    keys = [f"synthetic_{sequence}_scan_{i:06d}" for i in range(n_samples)]
    with ShardWriter(task_dir / "shards", prefix, 2, 10**7) as writer:
        for i, key in enumerate(keys):
            rng = np.random.default_rng([int(sequence), i])
            sizes = rng.integers(3, 9, 2)
            overlap = np.array([[1.0, 0.3], [0.3, 1.0]])
            members = encode_sample(key, {"sequence": sequence, "overlap": overlap}, np.tile(np.eye(4), (2, 1, 1)),
                                    sizes, rng.normal(size=(sizes.sum(), 3)), rng.random((sizes.sum(), 4)))
            writer.write(key, members, sample_row(split="train", dataset="synthetic", sequence=sequence, kind="scan",
                                                  view_sizes=sizes, overlap=overlap, descriptor="fpfh",
                                                  descriptor_dim=4))
    write_manifest(task_dir, writer.records, {"config": {"scan": {}}, "seed": 0, "version": "test"})
    return keys


def test_merge_expands_a_quoted_glob_and_rebases_the_shards(tmp_path, capsys):
    out = tmp_path / "out"
    keys = write_task(out / "tasks" / "00", "00", 3) + write_task(out / "tasks" / "01", "01", 2)
    assert merge_main([str(out), str(out / "tasks" / "*")]) == 0
    assert "merged 2 manifests: 5 samples in 3 shards (sequences 00, 01)" in capsys.readouterr().out
    samples, shards, run_info = read_manifest(out)
    assert sorted(samples["key"]) == sorted(keys)
    assert shards["shard"].str.startswith("tasks/").all()
    assert [part["manifest"] for part in run_info["merged_from"]] == ["tasks/00/manifest.parquet",
                                                                      "tasks/01/manifest.parquet"]
    with SampleReader(out) as merged, SampleReader(out / "tasks" / "01") as task:
        for key in task.keys:
            np.testing.assert_array_equal(merged.open(key).keypoints, task.open(key).keypoints)
    # A manifest file is as good as its folder, and merging again gives the same manifest.
    before = (out / "manifest.parquet").read_bytes()
    assert merge_main([str(out), str(out / "tasks" / "00" / "manifest.parquet"), str(out / "tasks" / "01")]) == 0
    assert (out / "manifest.parquet").read_bytes() == before


def test_merge_refuses_missing_unfinished_repeated_and_self_inputs(tmp_path):
    out = tmp_path / "out"
    write_task(out / "tasks" / "00", "00", 2)
    (out / "tasks" / "01").mkdir()  # a task that has not written its manifest yet
    with pytest.raises(CurationError, match=r"tasks/01 has no manifest.parquet \(has this array task finished\?\)"):
        merge_main([str(out), str(out / "tasks" / "*")])
    with pytest.raises(CurationError, match=r"matches nothing"):
        merge_main([str(out), str(tmp_path / "elsewhere" / "*")])
    with pytest.raises(CurationError, match=r"tasks/02 does not exist"):
        merge_main([str(out), str(out / "tasks" / "00"), str(out / "tasks" / "02")])
    with pytest.raises(CurationError, match=r"tasks/00/manifest.parquet is given twice"):
        merge_main([str(out), str(out / "tasks" / "00"), str(out / "tasks" / "00" / "manifest.parquet")])
    with pytest.raises(CurationError, match=r"is the merge output"):
        merge_main([str(out / "tasks" / "00"), str(out / "tasks" / "00")])
    assert not (out / "manifest.parquet").exists()


def test_curate_cli_dispatches_merge_and_exits_2_on_bad_input(tmp_path, capsys):
    from curate.cli import main

    write_task(tmp_path / "tasks" / "00", "00", 2)
    assert main(["merge", str(tmp_path / "out"), str(tmp_path / "tasks" / "00")]) == 0
    assert main(["merge", str(tmp_path / "out"), str(tmp_path / "none" / "*")]) == 2
    assert "curate: error: curate merge:" in capsys.readouterr().err


# --- the cluster ---------------------------------------------------------------------------------


def _running(daemon: str) -> bool:
    return subprocess.run(["pgrep", "-x", daemon], capture_output=True).returncode == 0


def _tail(text: str, lines: int = 5) -> str:
    return " | ".join(text.strip().splitlines()[-lines:])


def _install_slurm() -> str | None:
    """apt-get install slurm-wlm munge; the reason it failed, or None."""
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return "not root or no apt-get"
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "-qq", "slurm-wlm", "munge"]
    try:
        if subprocess.run(install, capture_output=True, env=env, timeout=240).returncode != 0:
            subprocess.run(["apt-get", "update", "-qq"], capture_output=True, env=env, timeout=120)
            result = subprocess.run(install, capture_output=True, text=True, env=env, timeout=240)
            if result.returncode != 0:
                return f"apt-get install slurm-wlm munge failed: {_tail(result.stderr)}"
    except subprocess.TimeoutExpired:
        return "apt-get install slurm-wlm munge timed out"
    return None


def _stop(daemon: str) -> None:
    try:
        pid = int(DAEMON_PID_FILES[daemon].read_text().split()[0])
        os.kill(pid, signal.SIGTERM)
    except (OSError, ValueError, IndexError):
        return
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except OSError:
            return
        time.sleep(0.2)


class Slurm:
    """sbatch / scontrol / scancel with bounded waits; remembers every job it submitted."""

    def __init__(self):
        self.jobs: list[str] = []
        self.cpus = 0  # of the one node

    def sbatch(self, *args) -> str:
        """Submit with the job environment (sbatch's default --export=ALL passes it on); returns the job id."""
        result = subprocess.run(["sbatch", "--parsable", *map(str, args)], capture_output=True, text=True, timeout=60,
                                env=job_environment())
        assert result.returncode == 0, f"sbatch {' '.join(map(str, args))}: {result.stderr.strip()}"
        job = result.stdout.strip().split(";")[0]
        self.jobs.append(job)
        return job

    def control(self, *args) -> str:
        result = subprocess.run(["scontrol", *map(str, args)], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, f"scontrol {' '.join(map(str, args))}: {result.stderr.strip()}"
        return result.stdout

    def records(self, job: str) -> list[dict[str, str]]:
        """One dict per job (one per array task) of the fields this module reads."""
        fields = ("JobId", "ArrayTaskId", "JobState", "Reason", "Restarts", "ExitCode", "BatchHost")
        return [{name: match.group(1) for name in fields if (match := re.search(rf"\b{name}=(\S+)", line))}
                for line in self.control("show", "job", "-o", job).splitlines() if line.strip()]

    def wait(self, job: str, until, timeout_s: float, what: str, poll_s: float = 0.5) -> list[dict[str, str]]:
        """Poll `scontrol show job` until `until(records)`; fails at the timeout, or at once when the job ended."""
        deadline = time.monotonic() + timeout_s
        while True:
            records = self.records(job)
            if until(records):
                return records
            if records and all(r["JobState"] in FINISHED_STATES for r in records):
                raise AssertionError(f"job {job} ended before its {what}: {records}")
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job}: no {what} within {timeout_s:.0f} s; now {records}")
            time.sleep(poll_s)

    def wait_finished(self, job: str, timeout_s: float) -> list[dict[str, str]]:
        return self.wait(job, lambda rs: rs and all(r["JobState"] in FINISHED_STATES for r in rs), timeout_s,
                         "end")

    def cancel_all(self) -> None:
        for job in self.jobs:
            subprocess.run(["scancel", job], capture_output=True, timeout=60)
        deadline = time.monotonic() + 60
        for job in self.jobs:
            while time.monotonic() < deadline:
                result = subprocess.run(["scontrol", "show", "job", "-o", job], capture_output=True, text=True,
                                        timeout=60)
                states = re.findall(r"\bJobState=(\S+)", result.stdout)
                if result.returncode != 0 or all(s in FINISHED_STATES for s in states):
                    break
                time.sleep(0.5)


@pytest.fixture(scope="module")
def slurm(shared_root):
    local_slurm = shared_root / "tools" / "local-slurm.sh"
    if not local_slurm.is_file():
        pytest.skip(f"{local_slurm} not found (set RAP_SHARED)")
    if any(shutil.which(b) is None for b in SLURM_BINARIES):
        reason = _install_slurm()
        missing = [b for b in SLURM_BINARIES if shutil.which(b) is None]
        if missing:
            pytest.skip(f"SLURM is not installed ({', '.join(missing)} missing) and cannot be: {reason}")
    already_running = {daemon: _running(daemon) for daemon in DAEMON_PID_FILES}
    # nproc, which the script sizes the node with, honours OMP_NUM_THREADS: the node must get every core.
    environment = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_THREAD_LIMIT")}
    try:
        result = subprocess.run(["bash", str(local_slurm)], capture_output=True, text=True, timeout=120,
                                env=environment)
    except subprocess.TimeoutExpired:
        result = None
    cluster = Slurm()
    try:
        if result is None or result.returncode != 0:
            pytest.skip("the local SLURM did not start: "
                        + ("timed out" if result is None else _tail(result.stdout + result.stderr)))
        cluster.cpus = int(subprocess.run(["sinfo", "-h", "-o", "%c"], capture_output=True, text=True,
                                          timeout=60).stdout.split()[0])
        yield cluster
    finally:
        cluster.cancel_all()
        for daemon, was_running in already_running.items():
            if not was_running:
                _stop(daemon)


def job_environment() -> dict[str, str]:
    """The environment sbatch passes on (--export=ALL): the project's CLIs must be on PATH."""
    for command in ("curate", "rap-train"):
        assert shutil.which(command), f"{command} is not on PATH: install the project (pip install -e .)"
    return {**os.environ, "OMP_NUM_THREADS": "1"}


# --- slurm/curate.sbatch: a job array, one sequence per task, and the merge -----------------------


@pytest.fixture(scope="module")
def curated(slurm, tmp_path_factory) -> dict:
    """Two sequences curated by a 2-task array after a failed first submission, then merged."""
    base = tmp_path_factory.mktemp("slurm-curate")
    recording, out = base / "recording", base / "curated"
    write_synthetic(recording, frames=14, seed=3, sequences=("00", "01"), lidar=LidarModel(beams=32, columns=900))

    def submit(array: str) -> tuple[str, str]:
        tasks = slurm.sbatch(f"--array={array}", "--cpus-per-task=1", f"--chdir={base}",
                             f"--output={base}/curate-%A_%a.out", REPO / "slurm" / "curate.sbatch",
                             out, "00,01", "--dataset", "synthetic", "--root", recording, *FAST_CURATION)
        merge = slurm.sbatch(f"--dependency=afterok:{tasks}", "--kill-on-invalid-dep=yes", "--job-name=curate-merge",
                             f"--chdir={base}", f"--output={base}/merge-%j.out",
                             "--wrap", f"curate merge {out} '{out}/tasks/*'")
        return tasks, merge

    # A first submission with one array task too many: that task fails, so the merge never runs.
    first_tasks, first_merge = submit("0-2")
    first = {r["ArrayTaskId"]: r for r in slurm.wait_finished(first_tasks, 300)}
    merge_after_failure = slurm.wait_finished(first_merge, 60)
    shards_before = {p: p.stat().st_mtime_ns for p in out.glob("tasks/*/shards/*.tar")}
    # Resubmitting the corrected command resumes: the finished sequences are not curated again.
    tasks, merge = submit("0-1")
    resubmitted = slurm.wait_finished(tasks, 240)
    merged = slurm.wait_finished(merge, 120)
    return {"base": base, "out": out, "first": first, "merge_after_failure": merge_after_failure,
            "shards_before": shards_before, "tasks": resubmitted, "merge": merged, "merge_job": merge}


def test_curate_array_task_out_of_range_fails_and_the_merge_does_not_run(curated):
    first = curated["first"]
    assert {task: r["JobState"] for task, r in first.items()} == {"0": "COMPLETED", "1": "COMPLETED", "2": "FAILED"}
    assert first["2"]["ExitCode"] == "2:0"
    log = next(curated["base"].glob("curate-*_2.out")).read_text()
    assert "array task 2 but only 2 sequences (00,01)" in log
    assert curated["merge_after_failure"][0]["JobState"] == "CANCELLED"


def test_curate_array_resumes_and_merges_both_sequences(curated):
    out = curated["out"]
    assert all(r["JobState"] == "COMPLETED" and r["ExitCode"] == "0:0" for r in curated["tasks"])
    merge_log = curated["base"] / f"merge-{curated['merge_job']}.out"
    assert curated["merge"][0]["JobState"] == "COMPLETED", _tail(merge_log.read_text())
    assert "merged 2 manifests" in merge_log.read_text()
    # Resumed, not redone: the shards of the first submission are untouched.
    assert len(curated["shards_before"]) == 2
    assert all(p.stat().st_mtime_ns == t for p, t in curated["shards_before"].items())
    samples, shards, _ = read_manifest(out)
    task_keys = {seq: list(read_manifest(out / "tasks" / seq)[0]["key"]) for seq in ("00", "01")}
    assert all(task_keys.values())
    assert sorted(samples["key"]) == sorted(task_keys["00"] + task_keys["01"])
    assert set(samples["sequence"]) == {"00", "01"}
    assert shards["shard"].str.match(r"tasks/0[01]/shards/synthetic-0[01]-scan-\d{6}\.tar").all()
    with SampleReader(out) as merged, SampleReader(out / "tasks" / "01") as task:
        assert len(merged) == len(samples)
        for key in merged.keys:
            sample = merged.open(key)
            assert sample.n_tokens == len(sample.keypoints) > 0
        for key in task.keys:
            np.testing.assert_array_equal(merged.open(key).features, task.open(key).features)


# --- slurm/train.sbatch: 2 ranks (gloo), preempted with USR1, requeued, resumed -------------------

TRAIN_STEPS = 12
PREEMPT_AFTER_STEP = 3  # the signal goes out once this step is logged, long before the last one


def train_steps_logged(metrics: Path) -> int:
    """The newest train step in a metrics.jsonl that rank 0 may still be writing."""
    steps = [0]
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            try:
                record = json.loads(line)
            except ValueError:  # the line being written
                continue
            if record["kind"] == "train":
                steps.append(record["step"])
    return max(steps)


def test_train_preempted_with_usr1_requeues_and_resumes_to_the_uninterrupted_loss(slurm, curated, tmp_path):
    from train.checkpoint import checkpoint_dir, list_checkpoints
    from train.plots import loss_curves
    from train.runlog import read_metrics

    def submit(name: str) -> str:
        return slurm.sbatch(
            "--nodes=1", "--ntasks-per-node=2", "--gpus-per-node=0", "--cpus-per-task=1", f"--job-name={name}",
            f"--chdir={tmp_path}", f"--output={tmp_path}/{name}.out", REPO / "slurm" / "train.sbatch",
            REPO / "configs" / "tiny.yaml", "device=cpu", f"out_dir={tmp_path / name}",
            f"data.manifests=[{{path: {curated['out']}}}]", f"loop.max_steps={TRAIN_STEPS}", "loop.val_every=0",
            "loop.ckpt_every_steps=0", "loop.tensorboard=false")

    assert slurm.cpus >= 2, f"the local SLURM node has {slurm.cpus} CPU; two ranks need 2 (was it started with " \
                            "OMP_NUM_THREADS=1? nproc honours it)"
    preempted = submit("preempted")
    run, log_file = tmp_path / "preempted", tmp_path / "preempted.out"
    deadline = time.monotonic() + 180
    while train_steps_logged(run / "metrics.jsonl") < PREEMPT_AFTER_STEP:
        job = slurm.records(preempted)[0]
        assert job["JobState"] in ("PENDING", "RUNNING") and time.monotonic() < deadline, \
            (f"job {preempted} ({job['JobState']}, {job['Reason']}) logged no step {PREEMPT_AFTER_STEP}: "
             + (_tail(log_file.read_text(), 12) if log_file.exists() else "no output"))
        time.sleep(0.2)
    # The warning as SLURM gives it before the time limit: to the batch shell, which forwards it.
    subprocess.run(["scancel", "--signal=USR1", "--batch", preempted], check=True, timeout=60)
    requeued = slurm.wait(preempted, lambda rs: rs[0]["Restarts"] == "1" and rs[0]["JobState"] == "PENDING", 120,
                          "requeue")[0]
    assert requeued["Reason"] == "BeginTime"
    (checkpoint,) = list_checkpoints(checkpoint_dir(run))
    stop = [r for r in read_metrics(run / "metrics.jsonl") if r["kind"] == "stop"]
    assert [s["status"] for s in stop] == ["preempted"]
    stopped_at = stop[0]["step"]
    assert PREEMPT_AFTER_STEP <= stopped_at < TRAIN_STEPS and checkpoint.name == f"step_{stopped_at:09d}.pt"
    slurm.control("update", f"jobid={preempted}", "StartTime=now")

    reference = submit("reference")
    for job in (preempted, reference):
        (record,) = slurm.wait_finished(job, 300)
        log = (tmp_path / f"{'preempted' if job == preempted else 'reference'}.out").read_text()
        assert (record["JobState"], record["ExitCode"]) == ("COMPLETED", "0:0"), _tail(log, 12)
    log = (tmp_path / "preempted.out").read_text()
    assert "train.sbatch: SIGUSR1 received, forwarding it to the training ranks" in log
    assert "requeued the SLURM job" in log and "(restart 1)" in log
    first_run = log.split("(restart 1)")[0]
    assert "train.sbatch: rap-train exited with 75" in first_run, "a rank did not exit cleanly with 75 after the stop"
    assert f"resumed from {checkpoint}" in log

    records = read_metrics(run / "metrics.jsonl")
    assert [r["status"] for r in records if r["kind"] == "stop"] == ["preempted", "finished"]
    assert [r["step"] for r in records if r["kind"] == "resume"] == [stopped_at]
    resumed, uninterrupted = loss_curves(records), loss_curves(read_metrics(tmp_path / "reference" / "metrics.jsonl"))
    assert sorted(resumed["train"]) == list(range(1, TRAIN_STEPS + 1))
    # Bit for bit on CPU: every step after the resume, and so the final loss, equals the uninterrupted run's.
    assert resumed == uninterrupted
    assert resumed["train"][TRAIN_STEPS] == uninterrupted["train"][TRAIN_STEPS]
