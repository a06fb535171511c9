"""What rap-train does outside its training steps: the loss plot (matplotlib's Figure API, an atomic
write) and deterministic algorithms set without importing torch._inductor."""

from __future__ import annotations

import os
import subprocess
import sys

from PIL import Image

from train.plots import plot_loss_curves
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


def test_the_loss_curves_are_a_png_written_atomically(tmp_path):
    log = write_metrics(tmp_path)
    (tmp_path / "loss_curves.png").write_text("an older plot")
    assert plot_loss_curves(log.metrics_path, tmp_path / "loss_curves.png") == tmp_path / "loss_curves.png"
    assert_png(tmp_path / "loss_curves.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["loss_curves.png", "metrics.jsonl"]  # no temporary left


def test_nothing_to_plot_leaves_no_file(tmp_path):
    log = RunLog(tmp_path, enabled=True, tensorboard=False)
    log.record("run", 0, {"version": "x"})
    assert plot_loss_curves(log.metrics_path, tmp_path / "loss_curves.png") is None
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
