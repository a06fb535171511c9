"""Per-dataset data rules of the training mixture: rotations, scale jitter and sample limits.

Each `data.manifests` entry (a `train.data.ManifestSource`, which extends `DatasetRules`) may set,
for the samples of its manifest (RAP's data config names in brackets):

    rotation      yaw_tilt | so3 | none: the training rotation of each view (`dataset_configs.<name>.
                  yaw_augmentation`: true is yaw_tilt, false is so3: RAP then draws a uniform rotation)
    max_tilt_deg  roll and pitch bound of yaw_tilt, degrees (`roll_pitch_range`)
    scale_jitter  [lo, hi]: the canonical scale is multiplied by U(lo, hi) (`random_scale_range`)
    sample_limit  at most this many of the manifest's samples per epoch, a fresh subset each epoch
                  (`dataset_sample_limits`); it caps round(weight * samples)

A value left unset comes from the preset of the manifest's dataset(s) (the manifest's `dataset`
column, a manifests/datasets.yaml name), then from the `canonical` section. The presets' rule:
object-centric data (`OBJECT_PRESETS`) trains with uniform SO(3) rotations, since objects have no
gravity direction; LiDAR and gravity-aligned indoor data take the `canonical` section's defaults
(yaw uniform, roll and pitch within +-10 degrees, scale U(0.9, 1.1)), as RAP's do.

The rotations turn each view in its own frame (rap_model.canonical). A LiDAR's frame is close to
gravity-aligned; a depth camera's view stays in the camera's frame (curate.sources.depth aligns the
poses, not the points), so there "yaw" turns about the optical axis: set `rotation: so3` on such an
entry to train with every orientation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from rap_model.canonical import CanonicalConfig, Rotation
from rap_model.config_io import check_choices

from .errors import TrainConfigError, TrainDataError, check

OBJECT_PRESETS = frozenset({"modelnet40"})  # manifests/datasets.yaml presets of object-centric data


@dataclass(frozen=True)
class DatasetRules:
    """One dataset's data rules; None: the preset's or the `canonical` section's value."""

    rotation: Rotation | None = None
    max_tilt_deg: float | None = None
    scale_jitter: tuple[float, float] | None = None
    sample_limit: int | None = None

    def __post_init__(self):
        check_choices(self, TrainConfigError)
        check(self.max_tilt_deg is None or 0 <= self.max_tilt_deg <= 90, "max_tilt_deg",
              f"must be in [0, 90] or null, got {self.max_tilt_deg}")
        if self.scale_jitter is not None:
            lo, hi = self.scale_jitter
            check(0 < lo <= hi, "scale_jitter", f"must satisfy 0 < lo <= hi, got {list(self.scale_jitter)}")
        check(self.sample_limit is None or self.sample_limit >= 1, "sample_limit",
              f"must be >= 1 or null, got {self.sample_limit}")


def preset_rotation(manifest: Path, datasets: Sequence[str]) -> Rotation | None:
    """The presets' rotation for a manifest holding `datasets`: so3 for object data, else None."""
    objects = [name for name in datasets if name in OBJECT_PRESETS]
    if objects and len(objects) < len(datasets):
        scenes = sorted(set(datasets) - set(objects))
        raise TrainDataError(f"{manifest}: holds object data ({', '.join(objects)}) and scene data "
                             f"({', '.join(scenes)}); their default rotations differ, so give its data.manifests "
                             "entry a rotation (yaw_tilt, so3 or none)")
    return "so3" if objects else None


def source_canonical(rules: DatasetRules, manifest: Path, datasets: Sequence[str],
                     canonical: CanonicalConfig) -> CanonicalConfig:
    """The canonicalization of one manifest's training samples (see the module docstring)."""
    rotation = rules.rotation or preset_rotation(manifest, datasets) or canonical.rotation
    return dataclasses.replace(
        canonical,
        rotation=rotation,
        max_tilt_deg=canonical.max_tilt_deg if rules.max_tilt_deg is None else rules.max_tilt_deg,
        scale_jitter=canonical.scale_jitter if rules.scale_jitter is None else tuple(rules.scale_jitter),
    )


def source_canonicals(rules: Sequence[DatasetRules], manifests: Sequence[Path], datasets: Sequence[Sequence[str]],
                      canonical: CanonicalConfig) -> list[CanonicalConfig]:
    """Per manifest (a SampleIndex's `manifests` and `datasets`, in data.manifests order) its canonicalization."""
    if not len(rules) == len(manifests) == len(datasets):
        raise ValueError(f"source_canonicals: {len(rules)} rules for {len(manifests)} manifests")
    return [source_canonical(r, m, d, canonical) for r, m, d in zip(rules, manifests, datasets)]


def rules_summary(manifests: Sequence[Path], canonicals: Sequence[CanonicalConfig]) -> str:
    lines = ["training augmentation per manifest:"]
    for path, config in zip(manifests, canonicals):
        tilt = f" (roll/pitch within {config.max_tilt_deg:g} deg)" if config.rotation == "yaw_tilt" else ""
        lo, hi = config.scale_jitter
        lines.append(f"  {path}: rotation {config.rotation}{tilt}, scale x U({lo:g}, {hi:g})")
    return "\n".join(lines)
