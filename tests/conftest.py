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
