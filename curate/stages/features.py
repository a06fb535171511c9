"""Keypoints and local descriptors of one view, exactly as rap_model.register() computes them at inference
(rap_model.features); the built descriptor is kept per process, since learned ones load weights."""

from __future__ import annotations

import json

import numpy as np

from ..config import CurateConfig, DescriptorConfig

_BUILT: dict[str, object] = {}


def descriptor_for(config: DescriptorConfig):
    key = json.dumps(config.__dict__, sort_keys=True, default=str)
    if key not in _BUILT:
        _BUILT.clear()  # one descriptor per process at a time: a run uses one
        _BUILT[key] = config.build()
    return _BUILT[key]


def describe_view(points: np.ndarray, config: CurateConfig, seed: int):
    """rap_model.features.ViewFeatures (keypoints, features) of a voxelized view in its own frame."""
    from rap_model.features import extract_view_features

    return extract_view_features(points, config.features, descriptor_for(config.descriptor), seed=seed)
