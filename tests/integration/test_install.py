"""What a fresh install must give: every module imports, every console script runs, every import is declared."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
import sysconfig
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("curate", "rap_model", "train")


def all_modules() -> list[str]:
    names = []
    for package in PACKAGES:
        module = importlib.import_module(package)
        names.append(package)
        names += [info.name for info in pkgutil.walk_packages(module.__path__, prefix=f"{package}.")]
    return names


def test_every_module_imports():
    modules = all_modules()
    assert len(modules) > 40 and "curate.sources.bags.container" in modules and "train.loop" in modules
    for name in modules:
        importlib.import_module(name)


def test_curation_does_not_import_torch():
    """curate runs without the model extra: importing its pipeline and CLI must not pull in torch."""
    code = "import sys, curate.cli, curate.pipeline, curate.sources.bags.source; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def console_scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


@pytest.mark.parametrize("command", [[name] for name in console_scripts()] +
                         [["curate", "synth"], ["curate", "inspect"], ["curate", "merge"]])
def test_console_script_help(command):
    """The installed entry points (not just the modules) start; `pip install -e .` made them."""
    executable = Path(sysconfig.get_path("scripts")) / command[0]
    assert executable.is_file(), f"{executable}: not installed (run scripts/setup.sh)"
    result = subprocess.run([str(executable), *command[1:], "--help"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage:") and " ".join(command) in result.stdout.splitlines()[0]


def test_every_import_is_declared(shared_root):
    """../shared/tools/check-deps.py maps each import to its distribution and compares with pyproject.toml."""
    tool = shared_root / "tools" / "check-deps.py"
    if not tool.is_file():
        pytest.skip(f"{tool} not found")
    result = subprocess.run([sys.executable, str(tool), "--optional", "flash-attn"], cwd=REPO, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "not declared" not in result.stdout


def test_a_built_wheel_carries_the_presets_and_the_default_weights(tmp_path):
    """A non-editable install (the wheel) must find the dataset presets, the benchmark test scenes
    and MiniSpinNet's packaged weights: the wheel is unpacked and imported from alone."""
    import zipfile

    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp_path / "dist"), str(REPO)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "dist").glob("rap_train-*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = ("import curate.config as c, rap_model.features.minispinnet as m; "
            "assert str(c.__file__).startswith(sys.argv[1]), c.__file__; "
            "assert 'kitti' in c.load_presets() and c.benchmark_test_scenes('kitti'); "
            "assert m.PACKAGED_WEIGHTS.is_file() and str(m.PACKAGED_WEIGHTS).startswith(sys.argv[1])")
    result = subprocess.run([sys.executable, "-c", "import sys; " + code, str(site)], cwd=tmp_path,
                            env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(site)}, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
