"""Per-dataset data rules: their config keys, the presets' defaults and the precedence of values."""

from __future__ import annotations

from pathlib import Path

import pytest

from curate.config import load_presets
from rap_model.canonical import CanonicalConfig
from train.augment import OBJECT_PRESETS, DatasetRules, preset_rotation, rules_summary, source_canonical
from train.config import load_config
from train.errors import TrainConfigError, TrainDataError

M = Path("m/manifest.parquet")


def test_object_presets_train_in_so3_and_the_others_take_the_canonical_defaults():
    presets = load_presets()
    assert OBJECT_PRESETS <= set(presets)  # a renamed preset must not silently lose its rule
    for name in presets:
        config = source_canonical(DatasetRules(), M, [name], CanonicalConfig())
        if name in OBJECT_PRESETS:
            assert config.rotation == "so3", name
        else:  # LiDAR and gravity-aligned indoor data: yaw + roll/pitch within 10 degrees
            assert (config.rotation, config.max_tilt_deg, config.scale_jitter) == ("yaw_tilt", 10.0, (0.9, 1.1)), name


def test_an_entry_overrides_the_preset_which_overrides_the_canonical_section():
    canonical = CanonicalConfig(rotation="none", max_tilt_deg=5.0, scale_jitter=(0.8, 1.2), scale_margin=2.0)
    assert source_canonical(DatasetRules(), M, ["kitti"], canonical) == canonical
    assert source_canonical(DatasetRules(), M, ["modelnet40"], canonical).rotation == "so3"
    rules = DatasetRules(rotation="yaw_tilt", max_tilt_deg=60.0, scale_jitter=(1.0, 1.0))
    config = source_canonical(rules, M, ["modelnet40"], canonical)
    assert (config.rotation, config.max_tilt_deg, config.scale_jitter, config.scale_margin) == \
        ("yaw_tilt", 60.0, (1.0, 1.0), 2.0)
    summary = rules_summary([M], [config])
    assert "rotation yaw_tilt (roll/pitch within 60 deg), scale x U(1, 1)" in summary


def test_a_manifest_mixing_object_and_scene_data_needs_an_explicit_rotation():
    with pytest.raises(TrainDataError, match="m/manifest.parquet: holds object data .modelnet40. and scene data "
                                             ".kitti.*give its data.manifests entry a rotation"):
        preset_rotation(M, ["kitti", "modelnet40"])
    rules = DatasetRules(rotation="so3")
    assert source_canonical(rules, M, ["kitti", "modelnet40"], CanonicalConfig()).rotation == "so3"
    assert preset_rotation(M, []) is None  # an empty split


def test_rules_are_config_keys_of_each_manifest_entry():
    config = load_config(None, ["data.manifests=[{path: a, weight: 2, sample_limit: 5000}, "
                                "{path: b, rotation: so3, max_tilt_deg: 60, scale_jitter: [0.9, 1.1]}]"])
    a, b = config.data.manifests
    assert (a.path, a.weight, a.sample_limit, a.rotation) == ("a", 2.0, 5000, None)
    assert (b.rotation, b.max_tilt_deg, b.scale_jitter, b.sample_limit) == ("so3", 60.0, (0.9, 1.1), None)


@pytest.mark.parametrize("entry, key", [
    ("{path: a, rotation: yaw}", "data.manifests[0].rotation"),
    ("{path: a, max_tilt_deg: 95}", "data.manifests[0].max_tilt_deg"),
    ("{path: a, scale_jitter: [1.2, 1.1]}", "data.manifests[0].scale_jitter"),
    ("{path: a, sample_limit: 0}", "data.manifests[0].sample_limit"),
    ("{path: a, yaw_augmentation: false}", "data.manifests[0].yaw_augmentation"),
])
def test_bad_rules_give_one_line_naming_the_key(entry, key):
    with pytest.raises(TrainConfigError) as error:
        load_config(None, [f"data.manifests=[{entry}]"])
    assert "\n" not in str(error.value) and f"config key {key}" in str(error.value), str(error.value)
