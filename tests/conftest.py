import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_dir() -> Path:
    return Path(os.environ.get("RAP_SHARED", REPO.parent / "shared"))


def kitti_root() -> Path:
    data = Path(os.environ.get("RAP_TEST_DATA", shared_dir() / "data"))
    return data / "kitti" / "dataset"


@pytest.fixture(scope="session")
def shared_root() -> Path:
    """../shared (or $RAP_SHARED): test data, weights and tools; it may be missing (tests then skip)."""
    return shared_dir()


@pytest.fixture(scope="session")
def kitti_dataset() -> Path:
    root = kitti_root()
    if not (root / "sequences" / "00" / "velodyne").is_dir():
        pytest.skip(f"real KITTI test data not found at {root} (set RAP_TEST_DATA)")
    return root


@pytest.fixture(scope="session")
def shared_weights() -> Path:
    path = shared_dir() / "weights"
    if not path.is_dir():
        pytest.skip(f"pretrained descriptor weights not found at {path} (set RAP_SHARED)")
    return path


@pytest.fixture(scope="session")
def synthetic_recording(tmp_path_factory) -> Path:
    """A small synthetic KITTI-layout recording, sequence 00 only, 14 scans of 32 beams (read-only: copy it
    before damaging it)."""
    from curate.synth.layouts import write_synthetic
    from curate.synth.lidar import LidarModel

    root = tmp_path_factory.mktemp("synthetic_recording") / "recording"
    write_synthetic(root, frames=14, seed=3, sequences=("00",), lidar=LidarModel(beams=32, columns=900))
    return root


@pytest.fixture(scope="session")
def curated_synthetic(tmp_path_factory) -> Path:
    """A small real curation shared by the training tests (read-only: copy it before damaging it).

    14 synthetic scans per sequence (00 train, 01 validation), scan samples of 175-770 keypoints in
    2-8 views, FPFH 33-d features.
    """
    from curate.cli import main as curate_main
    from curate.synth.layouts import write_synthetic
    from curate.synth.lidar import LidarModel

    root = tmp_path_factory.mktemp("curated_synthetic")
    write_synthetic(root / "recording", frames=14, seed=3, sequences=("00", "01"), lidar=LidarModel(beams=32, columns=900))
    assert curate_main(["--dataset", "synthetic", "--root", str(root / "recording"), "--out", str(root / "curated"),
                        "--workers", "1", "--set", "features.voxel_size=0.5", "--set", "keyframes.min_distance=0.5",
                        # The first defaults' sparser keypoints (v_c = 8 v_d, k_min 32): small samples keep the
                        # training tests fast; the reference density is tested in test_curate.py.
                        "--set", "features.coverage_voxel=4.0", "--set", "features.k_min=32",
                        "--descriptor", "fpfh", "--no-progress"]) == 0
    return root / "curated"


def _torchrun_workers(launcher: int) -> dict[int, int]:
    workers, pending = {}, [launcher]
    while pending:
        pid = pending.pop()
        try:
            children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except FileNotFoundError:
            continue
        ranks = [e.split(b"=", 1)[1] for e in environ if e.startswith(b"RANK=")]
        if ranks and pid != launcher:
            workers[int(ranks[0])] = pid
        pending += [int(c) for c in children]
    return workers


@pytest.fixture
def worker_pids():
    """A function: rank -> pid of the torchrun workers under a launcher pid (read from /proc)."""
    return _torchrun_workers
