"""What rap-train does outside its training steps, kept off their path: the loss plot drawn by a warm
helper process (and by the trainer itself when the helper crashed), deterministic algorithms without
torch._inductor."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

from PIL import Image

from train.plots import LossPlotter
from train.runlog import RunLog


def write_metrics(out_dir, steps: int = 12) -> RunLog:
    log = RunLog(out_dir, enabled=True, tensorboard=False)
    for step in range(1, steps + 1):
        log.record("train", step, {"loss": 1.0 / step})
        if step % 4 == 0:
            log.record("val", step, {"loss": 1.5 / step})
    log.close()
    return log


def assert_png(path) -> None:
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size == (960, 540)  # 8 x 4.5 in at 120 dpi
        image.load()


def test_the_helper_draws_the_loss_curves(tmp_path, capfd):
    log = write_metrics(tmp_path)
    plotter = LossPlotter()
    pid = plotter.helper.pid
    plotter.plot(log.metrics_path, tmp_path / "loss_curves.png")
    assert_png(tmp_path / "loss_curves.png")
    assert plotter.helper.pid is None and not os.path.exists(f"/proc/{pid}")  # drawn there; it has ended
    assert "warning" not in capfd.readouterr().err


def test_a_crashed_helper_does_not_lose_the_plot(tmp_path, capfd):
    log = write_metrics(tmp_path)
    plotter = LossPlotter()
    os.kill(plotter.helper.pid, signal.SIGKILL)
    plotter.plot(log.metrics_path, tmp_path / "loss_curves.png")
    assert_png(tmp_path / "loss_curves.png")
    assert ("rap-train: warning: the helper process ended with exit status -9 before it replied; drawing "
            "loss_curves.png in this process") in capfd.readouterr().err


def test_nothing_to_plot_leaves_no_file(tmp_path):
    log = RunLog(tmp_path, enabled=True, tensorboard=False)
    log.record("run", 0, {"version": "x"})
    LossPlotter().plot(log.metrics_path, tmp_path / "loss_curves.png")
    assert not (tmp_path / "loss_curves.png").exists()


def test_deterministic_algorithms_are_set_and_restored_without_torch_inductor():
    code = ("import sys, torch\n"
            "from train.loop import _deterministic_algorithms\n"
            "_deterministic_algorithms(True, warn_only=True)\n"
            "on = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())\n"
            "_deterministic_algorithms(False, warn_only=False)\n"
            "off = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled())\n"
            "import torch._inductor.config as inductor\n"  # once loaded (torch.compile), the public call is used
            "_deterministic_algorithms(True, warn_only=False)\n"
            "print(on, off, inductor.deterministic, torch.are_deterministic_algorithms_enabled())\n")
    # The first import of torch._inductor must come from the line that asks for it, not before.
    tracer = ("import builtins, sys\n"
              "seen = []\n"
              "real = builtins.__import__\n"
              "def spy(name, *args, **kwargs):\n"
              "    if name.startswith('torch._inductor') and not seen:\n"
              "        seen.append(sys._getframe(1).f_code.co_filename)\n"
              "    return real(name, *args, **kwargs)\n"
              "builtins.__import__ = spy\n")
    done = subprocess.run([sys.executable, "-c", tracer + code + "print(seen)\n"], capture_output=True, text=True,
                          timeout=300, env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert done.returncode == 0, done.stderr
    flags, seen = done.stdout.splitlines()
    assert flags == "(True, True) (False, False) True True"
    assert seen == "['<string>']"
