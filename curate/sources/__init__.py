"""Recording readers: every source is a curate.frames.FrameSource, chosen by its layout.

- "folder": FolderSource (ROOT, or each ROOT/SEQ/, a folder of clouds + a poses file);
- "rosbag", "mcap": RecordingSource (ROS1 bags, ROS2 bag folders, bare MCAP; curate.sources.bags),
  read from the RecordingIndex that `prepare_recording` builds once per recording;
- "synthetic": what `curate synth` wrote to ROOT, as its ROOT/synthetic.json says: the KITTI layout
  (KittiSource) or, with distortion, the per-point-time folder layout (FolderSource on ROOT/sequences);
- "kitti" (and every preset converted to KITTI's layout): KittiSource.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import CurationError
from ..frames import FrameSource
from .bags.files import LAYOUTS as RECORDING_LAYOUTS
from .bags.files import find_recordings
from .folder import FolderSource, folder_sequences
from .kitti import KittiSource, kitti_sequences

SYNTHETIC_SUMMARY = "synthetic.json"

__all__ = ["RECORDING_LAYOUTS", "FolderSource", "KittiSource", "layout_of", "list_sequences", "open_source", "synthetic_layout"]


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
    layout: str | None = None,
    poses: str | Path | None = None,
    times: str | Path | None = None,
    index: str | Path | None = None,
    recording=None,
    point_time: bool = True,
) -> FrameSource:
    """dataset: the name recorded in the samples; layout: how the recording is stored (default:
    layout_of(dataset, None)); index and recording: for the rosbag and mcap layouts; point_time=False:
    folder sources leave per-point time unread (deskewing is off)."""
    root = Path(root)
    layout = layout or layout_of(dataset, None)
    if layout in RECORDING_LAYOUTS:
        from .bags.source import RecordingSource

        if index is None:
            raise CurationError(f"{root}: a {layout} recording is read from its index (curate.sources.bags.index)")
        return RecordingSource(index, dataset=dataset, layout=layout, recording=recording)
    if layout == "folder":
        return FolderSource(root, sequence, dataset=dataset, poses=poses, times=times, point_time=point_time)
    if layout == "synthetic" and synthetic_layout(root) == "folder":
        return FolderSource(root / "sequences", sequence, dataset=dataset, poses=poses, times=times,
                            point_time=point_time)
    return KittiSource(root, sequence, dataset=dataset, poses=poses, times=times)


def list_sequences(layout: str, root: str | Path) -> list[str]:
    root = Path(root)
    if layout in RECORDING_LAYOUTS:
        return list(find_recordings(layout, root))
    if layout == "folder":
        return folder_sequences(root)
    if layout == "synthetic" and synthetic_layout(root) == "folder":
        return folder_sequences(root / "sequences")
    return kitti_sequences(root)


def layout_of(dataset: str, source: str | None) -> str:
    """How a dataset's recording is stored: the --source / preset's recording.source, else by its name."""
    if source is not None:
        return source
    return dataset if dataset in ("folder", "synthetic", *RECORDING_LAYOUTS) else "kitti"
