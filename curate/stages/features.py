"""Keypoints and local descriptors of one view, exactly as rap_model.register() computes them at inference
(rap_model.features); the built descriptor is kept per process, since learned ones load weights."""

from __future__ import annotations

import hashlib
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


def descriptor_identity(config: CurateConfig) -> dict:
    """What a sample records of how its descriptors were made: the descriptor's own identity (name,
    dim, weights, patch convention) and the extraction convention (patch radius, the cloud the
    patches are cut from, the frame the view is described in). Any difference makes two samples'
    descriptors incomparable."""
    return {
        **descriptor_for(config.descriptor).identity(),
        "radius": config.features.patch_radius,
        "patch_context": config.features.patch_context,
        "frame": config.descriptor.frame,
    }


def descriptor_id(identity: dict) -> str:
    """The manifest's descriptor column: a hash of the identity less the patch radius. The radius follows
    each dataset's voxel size (patches are normalised by it, as RAP's mixture of 17 datasets is described
    with one MiniSpinNet at each dataset's scale), so datasets of other densities may be mixed in training;
    weights, dimension and conventions may not. The radius itself stays in each sample's meta."""
    comparable = {key: value for key, value in identity.items() if key != "radius"}
    return hashlib.sha256(json.dumps(comparable, sort_keys=True, default=str).encode()).hexdigest()[:16]


def describe_view(points: np.ndarray, config: CurateConfig, seed: int, pose: np.ndarray):
    """rap_model.features.ViewFeatures (keypoints, features) of a view; points and keypoints in the view's
    frame, whose world-from-view is `pose`. With descriptor.frame "gravity" the view is sampled and
    described rotated by the pose's rotation (z = the world's up), as RAP's extraction describes it."""
    from rap_model.features import extract_view_features

    rotation = np.asarray(pose, dtype=np.float64)[:3, :3] if config.descriptor.frame == "gravity" else None
    return extract_view_features(points, config.features, descriptor_for(config.descriptor), seed=seed, rotation=rotation)
