"""The `recording:` presets of manifests/datasets.yaml: present for the paper's LiDAR datasets, well formed.

Only yaml/pathlib/pytest: these checks are about the manifest file itself, independent of how curate's config
consumes it (curate.config.preset_overrides maps the config keys).
"""

from pathlib import Path

import pytest
import yaml

from curate.config import UP_RULES

MANIFEST = Path(__file__).resolve().parents[2] / "manifests" / "datasets.yaml"

# The paper's outdoor LiDAR table, without KITTI: curate reads KITTI's odometry layout natively
# (curate.sources.kitti), the other eleven are described by a `recording:` mapping.
LIDAR_TABLE = (
    "kitti360", "apollo", "nuscenes", "mulran", "boreas", "oxford_spires",
    "vbr", "urbannav", "wildplace", "helipr", "kitti_carla",
)
CONFIG_KEYS = ("source", "topic", "lidar_frame", "base_frame", "pose_topic",  # become curate config defaults
               "up", "max_depth", "depth_scale")
DOC_KEYS = ("distributed_as", "poses_file", "reference")  # documentation, required in every mapping
NUMBER_KEYS = ("max_depth", "depth_scale")  # depth cameras
SOURCES = ("rosbag", "mcap", "folder", "kitti", "tum", "redwood", "3dmatch-rgbd", "scannet", "modelnet", "fragments", "scannetpp")
BAG_SOURCES = ("rosbag", "mcap")


def recording_problems(name: str, recording) -> list[str]:
    """Every way `recording` breaks the documented schema, one line each (empty: well formed)."""
    if not isinstance(recording, dict):
        return [f"{name}: recording must be a mapping, got {type(recording).__name__}"]
    problems = []
    unknown = sorted(set(recording) - set(CONFIG_KEYS) - set(DOC_KEYS))
    if unknown:
        problems.append(f"{name}: undocumented recording keys {unknown}")
    for key in DOC_KEYS:
        if not isinstance(recording.get(key), str) or not recording[key].strip():
            problems.append(f"{name}: recording.{key} must be a non-empty string")
    for key in CONFIG_KEYS:
        if key in NUMBER_KEYS:
            value = recording.get(key)
            if key in recording and (isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0):
                problems.append(f"{name}: recording.{key} must be a positive number when present")
        elif key in recording and (not isinstance(recording[key], str) or not recording[key].strip()):
            problems.append(f"{name}: recording.{key} must be a non-empty string when present")
    if "up" in recording and recording["up"] not in UP_RULES:
        problems.append(f"{name}: recording.up {recording['up']!r} not one of {', '.join(UP_RULES)}")
    reference = recording.get("reference")
    if isinstance(reference, str) and (not reference.startswith(("http://", "https://")) or any(c.isspace() for c in reference)):
        problems.append(f"{name}: recording.reference {reference!r} is not an http(s) URL")
    source = recording.get("source")
    if source is not None and source not in SOURCES:
        problems.append(f"{name}: recording.source {source!r} not one of {', '.join(SOURCES)}")
    for key in ("topic", "pose_topic"):
        value = recording.get(key)
        if isinstance(value, str) and not value.startswith("/"):
            problems.append(f"{name}: recording.{key} {value!r} must start with '/'")
    # A topic only means something in a bag that curate reads as distributed.
    if any(key in recording for key in ("topic", "pose_topic", "lidar_frame", "base_frame")) and source not in BAG_SOURCES:
        problems.append(f"{name}: bag topics/frames given but recording.source is {source!r}, not a bag source")
    return problems


@pytest.fixture(scope="module")
def presets() -> dict:
    data = yaml.safe_load(MANIFEST.read_text())
    assert isinstance(data, dict), f"{MANIFEST}: top level is not a mapping"
    return data


def test_every_lidar_table_dataset_has_a_recording(presets):
    missing = [name for name in LIDAR_TABLE if "recording" not in presets.get(name, {})]
    assert not missing, f"no recording mapping for {missing}"


@pytest.mark.parametrize("name", LIDAR_TABLE)
def test_recording_is_well_formed(presets, name):
    assert recording_problems(name, presets[name]["recording"]) == []


def test_every_recording_in_the_file_is_well_formed(presets):
    problems = [p for name, entry in presets.items() if "recording" in entry for p in recording_problems(name, entry["recording"])]
    assert problems == []


def test_recordings_leave_the_table_rows_alone(presets):
    # The paper's table rows stay where preset_overrides reads them; recording is an extra key beside them.
    for name in LIDAR_TABLE:
        rows = [kind for kind in ("scan", "submap") if kind in presets[name]]
        assert rows, f"{name}: no scan/submap row"
        for kind in rows:
            assert {"n_max", "f_max", "d_max", "eps_overlap", "v_d"} <= set(presets[name][kind]), f"{name}/{kind}"


def test_bag_datasets_name_their_cloud_topic(presets):
    for name in LIDAR_TABLE:
        recording = presets[name]["recording"]
        if recording.get("source") in BAG_SOURCES:
            assert "topic" in recording, f"{name}: bag source without its PointCloud2 topic"


def test_header_comment_documents_every_key():
    header = []
    for line in MANIFEST.read_text().splitlines():
        if not line.startswith("#"):
            break
        header.append(line)
    header_text = "\n".join(header)
    for key in CONFIG_KEYS + DOC_KEYS:
        assert f"#   {key} " in header_text, f"{key} not described in the file's header comment"


@pytest.mark.parametrize(
    "recording, expected",
    [
        ("rosbag", "must be a mapping"),
        ({"distributed_as": "x", "poses_file": "y"}, "recording.reference must be a non-empty string"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "format": "z"}, "undocumented recording keys ['format']"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "www.e.org"}, "is not an http(s) URL"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org/a b"}, "is not an http(s) URL"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "source": "ros2"}, "not one of rosbag, mcap, folder, kitti"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "source": "rosbag", "topic": "points"}, "must start with '/'"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "source": "folder", "topic": "/points"}, "not a bag source"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "source": "mcap", "topic": "/p", "pose_topic": "odom"}, "must start with '/'"),
        ({"distributed_as": "", "poses_file": "y", "reference": "https://e.org"}, "recording.distributed_as must be a non-empty string"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "max_depth": "6"}, "recording.max_depth must be a positive number"),
        ({"distributed_as": "x", "poses_file": "y", "reference": "https://e.org", "up": "up"}, "recording.up 'up' not one of"),
    ],
)
def test_bad_recordings_are_rejected(recording, expected):
    problems = recording_problems("demo", recording)
    assert any(expected in p for p in problems), problems


def test_a_good_recording_has_no_problems():
    good = {"distributed_as": "ROS1 bags", "source": "rosbag", "topic": "/points", "lidar_frame": "lidar",
            "base_frame": "base_link", "pose_topic": "/odom", "poses_file": "TUM", "reference": "https://example.org/x"}
    assert recording_problems("demo", good) == []
