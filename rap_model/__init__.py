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
    "register": "rap_model.register",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rap_model' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_LAZY))
