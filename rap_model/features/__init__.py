"""The model's input features: keypoint selection and local descriptors.

Curation and `rap_model.register()` both call these, so that a model sees at inference exactly the
kind of input it was trained on. Only numpy is imported here; each descriptor brings its own
dependency (FPFH: open3d, MiniSpinNet: torch) when it is built.
"""

from .descriptors import Descriptor, available_descriptors, build_descriptor, register_descriptor
from .keypoints import KeypointConfig, ViewFeatures, extract_view_features, select_keypoints

__all__ = [
    "Descriptor",
    "KeypointConfig",
    "ViewFeatures",
    "available_descriptors",
    "build_descriptor",
    "extract_view_features",
    "register_descriptor",
    "select_keypoints",
]
