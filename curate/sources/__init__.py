"""Recording readers: every source is a curate.frames.FrameSource.

- "folder": FolderSource (ROOT/SEQ/ of clouds + poses file);
- "synthetic": what `curate synth` wrote to ROOT, as its ROOT/synthetic.json says: the KITTI layout
  (KittiSource) or, with distortion, the per-point-time folder layout (FolderSource on ROOT/sequences);
- any other dataset name (kitti and every preset converted to KITTI's layout): KittiSource.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import CurationError
from ..frames import FrameSource
from .folder import FolderSource, folder_sequences
from .kitti import KittiSource, kitti_sequences

SYNTHETIC_SUMMARY = "synthetic.json"

__all__ = ["FolderSource", "KittiSource", "list_sequences", "open_source", "synthetic_layout"]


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


def open_source(
    dataset: str,
    root: str | Path,
    sequence: str,
    *,
    poses: str | Path | None = None,
    times: str | Path | None = None,
) -> FrameSource:
    root = Path(root)
    if dataset == "folder":
        return FolderSource(root, sequence, dataset=dataset, poses=poses, times=times)
    if dataset == "synthetic" and synthetic_layout(root) == "folder":
        return FolderSource(root / "sequences", sequence, dataset=dataset, poses=poses, times=times)
    return KittiSource(root, sequence, dataset=dataset, poses=poses, times=times)


def list_sequences(dataset: str, root: str | Path) -> list[str]:
    root = Path(root)
    if dataset == "folder":
        return folder_sequences(root)
    if dataset == "synthetic" and synthetic_layout(root) == "folder":
        return folder_sequences(root / "sequences")
    return kitti_sequences(root)
