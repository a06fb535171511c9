"""The one seeding scheme (rap_model.seeding) and the registry every recording reader goes through."""

from __future__ import annotations

import zlib

import numpy as np

from curate.config import SOURCE_NAMES
from curate.sources import SOURCE_TYPES, source_type_of
from rap_model.seeding import int_seed, rng


def test_the_scheme_is_a_seed_sequence_of_the_run_seed_and_names():
    expected = np.random.default_rng([7, zlib.crc32(b"kitti"), zlib.crc32(b"00"), 1]).random(4)
    np.testing.assert_array_equal(rng(7, "kitti", "00", 1).random(4), expected)
    assert int_seed(7, "kitti", 3) == int_seed(7, "kitti", 3) != int_seed(8, "kitti", 3)
    assert 0 <= int_seed(0) < 2**63


def test_every_configurable_source_is_registered_with_its_options():
    assert set(SOURCE_NAMES) <= set(SOURCE_TYPES)
    assert {"kitti", "folder", "rosbag", "mcap", "synthetic"} <= set(SOURCE_TYPES)
    assert SOURCE_TYPES["rosbag"].options is SOURCE_TYPES["mcap"].options  # one option group for both
    assert {o.flag for o in SOURCE_TYPES["rosbag"].options} >= {"--topic", "--pose-source", "--point-time-unit"}
    assert SOURCE_TYPES["rosbag"].prepare is not None and SOURCE_TYPES["folder"].prepare is None
    assert source_type_of("kitti360", None) == "kitti" and source_type_of("folder", None) == "folder"
    assert source_type_of("kitti", "rosbag") == "rosbag"
