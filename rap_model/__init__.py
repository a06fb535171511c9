"""RAP: the alternating-attention flow model, its inference and its input features.

Public names are resolved lazily so that `import rap_model.features` (used by curation) never
imports torch.
"""

from importlib import import_module

__version__ = "0.1.0"

_LAZY = {
    # name: module that defines it
    "build_model": "rap_model.model",
    "RAPModel": "rap_model.model",
    "ModelConfig": "rap_model.model",
    "MODEL_CONFIGS": "rap_model.model",
    "save_checkpoint": "rap_model.checkpoint",
    "load_checkpoint": "rap_model.checkpoint",
    "check_descriptor": "rap_model.checkpoint",
    "CheckpointError": "rap_model.checkpoint",
    "register": "rap_model.registration",
    "register_keypoints": "rap_model.registration",
    "Registration": "rap_model.registration",
    "CanonicalConfig": "rap_model.canonical",
    "CanonicalSample": "rap_model.canonical",
    "PackedBatch": "rap_model.canonical",
    "canonicalize": "rap_model.canonical",
    "lift_poses": "rap_model.canonical",
    "pack_samples": "rap_model.canonical",
    "build_time_sampler": "rap_model.flow",
    "flow_matching_loss": "rap_model.flow",
    "flow_matching_step": "rap_model.flow",
    "SamplerConfig": "rap_model.sampling",
    "SampleResult": "rap_model.sampling",
    "sample_flow": "rap_model.sampling",
    "MultiViewMetrics": "rap_model.metrics",
    "evaluate_multiview": "rap_model.metrics",
    "relative_pose_errors": "rap_model.metrics",
    "kabsch": "rap_model.geometry",
    "segment_kabsch": "rap_model.geometry",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rap_model' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
