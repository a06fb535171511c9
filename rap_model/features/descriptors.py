"""The local-descriptor interface shared by curation and `rap_model.register()`.

A descriptor turns the neighbourhood (a ball of radius `radius` in the downsampled view) of each
keypoint into a fixed-length vector. Implementations import their heavy dependencies inside
themselves, so that choosing FPFH never imports torch and choosing MiniSpinNet never imports open3d.
"""

from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Descriptor(Protocol):
    """Computes one descriptor per keypoint from the points around it."""

    name: str
    dim: int

    def compute(self, points: np.ndarray, keypoints: np.ndarray, radius: float, seed: int = 0) -> np.ndarray:
        """Descriptors (K, dim) float32 for `keypoints` (K, 3) on the cloud `points` (P, 3).

        `radius` is the patch radius in the units of the points (20 * v_d by the paper's rule);
        `seed` fixes any randomness (e.g. the patch shuffle of MiniSpinNet).
        """
        ...

    def identity(self) -> dict:
        """What a sample records so that data from different descriptors is never mixed silently:
        at least `name` and `dim`, plus weights hash and conventions where they exist."""
        ...


_FACTORIES: dict[str, Callable[..., Descriptor]] = {}


def register_descriptor(name: str, factory: Callable[..., Descriptor]) -> None:
    _FACTORIES[name] = factory


def available_descriptors() -> list[str]:
    _register_builtin()
    return sorted(_FACTORIES)


def build_descriptor(name: str, **options) -> Descriptor:
    """The descriptor called `name` ("fpfh", "minispinnet"), built with its options."""
    _register_builtin()
    try:
        factory = _FACTORIES[name]
    except KeyError:
        raise ValueError(f"unknown descriptor {name!r}; available: {', '.join(available_descriptors())}") from None
    return factory(**options)


def _register_builtin() -> None:
    # Imported lazily: each module pulls in its own dependency (open3d, torch) only when built.
    if "fpfh" not in _FACTORIES:
        def fpfh(**options):
            from .fpfh import FPFHDescriptor
            return FPFHDescriptor(**options)
        register_descriptor("fpfh", fpfh)
    if "minispinnet" not in _FACTORIES:
        def minispinnet(**options):
            from .minispinnet import MiniSpinNetDescriptor
            return MiniSpinNetDescriptor(**options)
        register_descriptor("minispinnet", minispinnet)
