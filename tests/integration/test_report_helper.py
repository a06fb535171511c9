"""The report's figures drawn by the run's helper process: complete, valid PNGs when curate ends, drawn
while the run holds OUT, by the helper (curate itself never imports matplotlib) or, when the helper
crashed, by curate itself."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from curate.config import build_config
from curate.pipeline import CurationPipeline, RunOptions
from curate.sources import SourceSpec
from curate.synth.layouts import write_synthetic
from curate.synth.lidar import LidarModel
from processes import alive

FAST = {"features": {"voxel_size": 0.5}, "keyframes": {"min_distance": 0.5}, "descriptor": {"name": "fpfh"}}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic(root, frames=14, seed=3, sequences=("00",), lidar=LidarModel(beams=32, columns=900))
    return root


def assert_complete_figures(out: Path) -> list[str]:
    """Every figure summary.json lists is a whole PNG that decodes."""
    names = json.loads((out / "report" / "summary.json").read_text())["figures"]
    assert names[:3] == ["views.png", "tokens.png", "overlap.png"] and len(names) > 3  # and the previews
    for name in names:
        with Image.open(out / "report" / name) as image:
            assert image.format == "PNG"
            image.load()  # decodes every row: a truncated file raises
            assert image.size[0] > 500 and image.size[1] > 400
    assert sorted(p.name for p in (out / "report").glob("*.png")) == sorted(names)
    return names


def run_pipeline(root: Path, out: Path, on_written) -> None:
    """One in-process run; `on_written(pipeline)` when the summary is written, before the figures."""
    config = build_config("synthetic", "scan", ("test", FAST))
    pipeline = CurationPipeline({"scan": config}, RunOptions(out=out, workers=1, progress=False))
    pipeline.run([SourceSpec("synthetic", "synthetic", str(root), "00", point_time=False)],
                 on_written=lambda stats: on_written(pipeline))


def test_the_helper_draws_every_figure_before_the_run_lets_go_of_out(synthetic, tmp_path, capfd):
    out, seen = tmp_path / "out", {}

    def on_written(pipeline):  # the summary is out; the helper waits to draw
        seen["pid"] = pipeline.figures.helper.pid
        seen["alive"] = alive(seen["pid"])
        seen["lock"] = (out / ".lock").read_text().split()[0]
        seen["figures"] = list((out / "report").glob("*.png"))

    run_pipeline(synthetic, out, on_written)
    assert seen["alive"] and seen["lock"] == str(os.getpid()) and seen["figures"] == []
    assert not alive(seen["pid"])  # it had drawn and ended before run() returned, i.e. under OUT's lock
    assert (out / ".lock").read_text() == ""  # released after that
    assert_complete_figures(out)
    assert "warning" not in capfd.readouterr().err


def test_a_crashed_helper_does_not_lose_the_figures(synthetic, tmp_path, capfd):
    run_pipeline(synthetic, tmp_path / "out", lambda pipeline: os.kill(pipeline.figures.helper.pid, signal.SIGKILL))
    assert_complete_figures(tmp_path / "out")
    assert ("curate: warning: the helper process ended with exit status -9 before it replied; drawing the report's "
            "figures in this process") in capfd.readouterr().err


def test_curate_never_imports_matplotlib_nor_torch_for_fpfh_and_its_figures_are_complete_when_it_exits(synthetic,
                                                                                                      tmp_path):
    runner = ("import sys\n"
              "from curate.cli import main\n"
              "rc = main(sys.argv[1:])\n"
              "print('matplotlib' in sys.modules, 'torch' in sys.modules, 'pandas' in sys.modules)\n"
              "sys.exit(rc)\n")
    args = ["--dataset", "synthetic", "--root", str(synthetic), "--out", str(tmp_path / "out"), "--workers", "1",
            "--no-progress", "--descriptor", "fpfh", "--set", "features.voxel_size=0.5",
            "--set", "keyframes.min_distance=0.5", "--kind", "scan"]
    done = subprocess.run([sys.executable, "-c", runner, *args], capture_output=True, text=True, timeout=600,
                          env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "False False True"  # pandas: the manifest read back for the summary
    assert_complete_figures(tmp_path / "out")
