"""Splits: every preset has a validation rule, and each benchmark's test scenes (manifests/benchmark_test_scenes.yaml)
are kept out of training by name, one test per list."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from curate.config import build_config, load_presets
from curate.pipeline import split_of

LISTS = yaml.safe_load((Path(__file__).resolve().parents[2] / "manifests" / "benchmark_test_scenes.yaml").read_text())
HELD_OUT_BY_SOURCE = {"modelnet40": "the official test split (curate.sources.modelnet: held_out)"}


def kinds(dataset: str) -> list[str]:
    return [k for k in ("scan", "submap") if k in load_presets()[dataset]]


def test_every_preset_has_a_validation_rule():
    missing = [name for name, entry in load_presets().items()
               if not (entry.get("validation") or entry.get("validation_fraction")) and name not in HELD_OUT_BY_SOURCE]
    assert missing == []


def test_the_lists_are_well_formed():
    presets = load_presets()
    for name, entry in LISTS.items():
        assert set(entry) == {"benchmark", "datasets", "scenes", "reference"}, name
        assert entry["reference"].startswith("https://") and entry["benchmark"].strip(), name
        assert entry["datasets"] and all(d in presets for d in entry["datasets"]), name
        assert entry["scenes"] and all(isinstance(s, str) and s for s in entry["scenes"]), name
        assert len(set(entry["scenes"])) == len(entry["scenes"]), f"{name}: a scene listed twice"


def excluded(dataset: str, kind: str, sequence: str) -> bool:
    config = build_config(dataset, kind)
    # Several keys: a fraction split draws by key, a test scene must be validation for every one of them.
    return all(split_of(f"{dataset}_{sequence}_{kind}_{i:06d}", sequence, config) == "val" for i in range(50))


@pytest.mark.parametrize("name", sorted(LISTS))
def test_the_list_is_kept_out_of_training(name):
    entry = LISTS[name]
    for dataset in entry["datasets"]:
        for kind in kinds(dataset):
            assert set(entry["scenes"]) <= set(build_config(dataset, kind).split.test_scenes)
            for scene in entry["scenes"]:
                assert excluded(dataset, kind, scene), f"{dataset}/{kind}: {scene} reaches training"
                assert excluded(dataset, kind, f"{scene}-seq-01"), f"{dataset}/{kind}: {scene}-seq-01 reaches training"
            # A scene of the same dataset that no benchmark names is (mostly) training.
            config = build_config(dataset, kind)
            splits = [split_of(f"{dataset}_other_{kind}_{i:06d}", "other-scene", config) for i in range(50)]
            assert splits.count("train") > 25, f"{dataset}/{kind}: unlisted scenes are not trained on"


def test_a_scene_name_is_matched_whole():
    config = build_config("3dmatch", "scan")
    assert config.split.is_test_scene("sun3d-hotel_uc-scan3") and config.split.is_test_scene("sun3d-hotel_uc-scan3-seq-02")
    assert not config.split.is_test_scene("sun3d-hotel_uc-scan30")
    assert not config.split.is_test_scene("7-scenes-redkitchen_copy")
