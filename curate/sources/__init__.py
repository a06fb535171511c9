"""Recording readers: every source is a curate.frames.FrameSource, opened through the registry
(curate.sources.registry) by its source type's name:

- "kitti" (and every preset converted to KITTI's layout): KittiSource;
- "folder": FolderSource (ROOT, or each ROOT/SEQ/, a folder of clouds + a poses file);
- "rosbag", "mcap": RecordingSource (ROS1 bags, ROS2 bag folders, bare MCAP; curate.sources.bags), read
  from the RecordingIndex its prepare step builds once per recording;
- "synthetic": what `curate synth` wrote (curate.sources.synthetic);
- depth cameras (curate.sources.depth: back-projection, gravity): "tum", "redwood", "3dmatch-rgbd", "scannet",
  "scannetpp" (its iPhone captures);
- "modelnet": ModelNet40 meshes as two partial views per object (curate.sources.modelnet);
- "fragments": fused fragments with poses, 3DMatch's and NSS's (curate.sources.fragments).
"""

from __future__ import annotations

# each registers its source type
from . import folder, fragments, kitti, modelnet, redwood, scannet, scannetpp, synthetic, threedmatch_rgbd, tum  # noqa: F401
from .bags import source as _bags  # noqa: F401
from .folder import FolderSource
from .kitti import KittiSource
from .registry import SOURCE_TYPES, PrepareContext, SourceOption, SourceSpec, SourceType, source_type

__all__ = ["SOURCE_TYPES", "FolderSource", "KittiSource", "PrepareContext", "SourceOption", "SourceSpec",
           "SourceType", "list_sequences", "open_source", "source_type", "source_type_of"]


def source_type_of(dataset: str, source: str | None) -> str:
    """The source type that reads a dataset: --source / the preset's recording.source, else the one named
    like the dataset (folder, rosbag, mcap, synthetic), else KITTI's layout (the paper's LiDAR presets)."""
    if source is not None:
        return source
    return dataset if dataset in SOURCE_TYPES else "kitti"


def list_sequences(source: str, root) -> list[str]:
    from pathlib import Path

    return source_type(source).sequences(Path(root))


def open_source(dataset: str, root, sequence: str, *, source: str | None = None, **options):
    """One sequence's FrameSource (options: the SourceSpec fields poses, times, point_time, recording, index)."""
    spec = SourceSpec(dataset, source or source_type_of(dataset, None), str(root), sequence, **options)
    return spec.open()
