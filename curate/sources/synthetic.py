"""The embedded synthetic recording (`curate synth`), read as its ROOT/synthetic.json says: the KITTI
layout (KittiSource on ROOT) or, with distortion, the per-point-time folder layout (FolderSource on
ROOT/sequences)."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import CurationError
from .folder import FolderSource, folder_sequences
from .kitti import KittiSource, kitti_sequences
from .registry import SourceSpec, SourceType, register

SYNTHETIC_SUMMARY = "synthetic.json"


def synthetic_layout(root: str | Path) -> str:
    """"kitti" or "folder", from ROOT/synthetic.json."""
    path = Path(root) / SYNTHETIC_SUMMARY
    try:
        layout = json.loads(path.read_text())["layout"]
    except OSError as e:
        raise CurationError(f"{path}: cannot read ({e.strerror}); write one with `curate synth`") from None
    except (ValueError, KeyError, TypeError):
        raise CurationError(f"{path}: not a synthetic recording summary (no 'layout')") from None
    if layout not in ("kitti", "folder"):
        raise CurationError(f"{path}: unknown layout {layout!r}")
    return layout


def synthetic_sequences(root: Path) -> list[str]:
    return folder_sequences(Path(root) / "sequences") if synthetic_layout(root) == "folder" else kitti_sequences(root)


def open_synthetic(spec: SourceSpec):
    if synthetic_layout(spec.root) == "folder":
        return FolderSource(Path(spec.root) / "sequences", spec.sequence, dataset=spec.dataset, poses=spec.poses,
                            times=spec.times, point_time=spec.point_time)
    return KittiSource(spec.root, spec.sequence, dataset=spec.dataset, poses=spec.poses, times=spec.times)


register(SourceType(
    name="synthetic",
    summary="what `curate synth` wrote (its synthetic.json names the layout)",
    sequences=synthetic_sequences,
    open=open_synthetic,
))
