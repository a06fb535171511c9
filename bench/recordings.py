"""Robot-recording reading: scanning (the index pass) and keyframe decode + deskew, per container.

    python -m bench.recordings [--frames 100] [--beams 64] [--containers rosbag1 ros2-sqlite3 ros2-mcap mcap]
                               [--workdir /tmp/rap-bench-recordings]

For each container, one synthetic recording (distorted sweeps, velodyne layout, /tf at 50 Hz, an odometry
topic and extra /imu and /status topics) is written once (kept in --workdir), then, in this process:
- scanning: the streaming index pass over the cloud and /tf topics (header stamps peeked, poses from /tf):
  messages/s and scans/s, and how many clouds it deserialized (target: 1, the layout check of frame 0);
- keyframes: every keyframe (the default selection, 1 m / 10 degrees) read through the container's index,
  deserialized, decoded and deskewed: scans/s (target >= 50) and seconds per stage;
- the ratio of a keyframe's cost to a non-keyframe's (its share of the index pass): what skipping
  deserialization saves;
- deskewing against its baseline, kiss-icp's Preprocessor (one SE(3) exponential per point), on
  the same keyframes of the first container;
- the peak of memory allocated during a second index pass (tracemalloc, numpy included) against the
  recording's size: the pass holds one message at a time, not the recording.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections import defaultdict
from pathlib import Path

import numpy as np

CONTAINERS = ("rosbag1", "ros2-sqlite3", "ros2-mcap", "mcap")
BASELINE_FRAMES = 10


def kiss_icp_deskew_seconds(frame, times: np.ndarray, poses: np.ndarray) -> float:
    """Seconds kiss-icp's Preprocessor takes for the correction curate.stages.deskew computes."""
    from kiss_icp.preprocess import Preprocessor

    from curate.sources.trajectory import interpolate_pose

    t_min, t_max = frame.point_time.min(), frame.point_time.max()
    start, end = interpolate_pose(times, poses, np.array([t_min, t_max]))
    preprocessor = Preprocessor(max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=1)
    points = np.asarray(frame.points, dtype=np.float64)
    t0 = time.perf_counter()
    preprocessor.preprocess(points, frame.point_time - t_min, np.linalg.solve(start, end))
    return time.perf_counter() - t0


def recording(workdir: Path, container: str, frames: int, beams: int) -> Path:
    from curate.synth.bags import write_synthetic_bag
    from curate.synth.lidar import LidarModel

    folder = workdir / f"{container}-{frames}x{beams}"
    name = "00.bag" if container == "rosbag1" else "00.mcap" if container == "mcap" else "00"
    if not (folder / name).exists():
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        write_synthetic_bag(folder / name, container, frames=frames, lidar=LidarModel(beams=beams))
        print(f"wrote {folder / name} in {time.perf_counter() - t0:.1f} s")
    return folder


def measure(folder: Path, container: str) -> dict:
    from curate.config import DeskewConfig, KeyframeConfig, RecordingConfig
    from curate.frames import Frame
    from curate.sources.bags import container as containers
    from curate.sources.bags.files import find_recordings
    from curate.sources.bags.index import build_index
    from curate.sources.bags.pointcloud2 import decode_pointcloud2
    from curate.sources.bags.source import RecordingSource
    from curate.stages.deskew import deskew_frame
    from curate.stages.keyframes import select_keyframes

    layout = "mcap" if container == "mcap" else "rosbag"
    files = next(iter(find_recordings(layout, folder).values()))
    size = sum(p.stat().st_size for path in files.paths for p in ([path] if path.is_file() else path.iterdir()))
    recording_config = RecordingConfig()

    deserialized: dict = defaultdict(int)
    originals = {cls: cls.deserialize for cls in (containers.BagReader, containers.McapScanReader)}
    for cls, original in originals.items():
        def counting(self, data, msgtype, _original=original):
            deserialized[msgtype] += 1
            return _original(self, data, msgtype)

        cls.deserialize = counting
    try:
        t0 = time.perf_counter()
        index = build_index(files, recording_config, poses_file=None, odometry={}, progress=False)
        scan_seconds = time.perf_counter() - t0
        index_clouds = deserialized["sensor_msgs/msg/PointCloud2"]
        tracemalloc.start()  # a second pass: tracemalloc slows allocation, so not the timed one
        build_index(files, recording_config, poses_file=None, odometry={}, progress=False)
        index_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        path = folder / "bench-index.npz"
        index.save(path)
        source = RecordingSource(path, dataset="bench", layout=layout, recording=recording_config)
        keyframes = select_keyframes(source.poses, source.times, KeyframeConfig())
        seconds: dict = defaultdict(float)
        baseline: list = []
        reader = containers.open_container(files, index.info.get("catalog") or None)
        deskew = DeskewConfig()
        points = 0
        for k in keyframes:
            t0 = time.perf_counter()
            data = reader.read(index.topic, tuple(int(v) for v in index.locators[k]))
            t1 = time.perf_counter()
            message = reader.deserialize(data, index.msgtype)
            t2 = time.perf_counter()
            cloud = decode_pointcloud2(message, stamp=float(source.times[k]), sweep_period=index.sweep_period)
            t3 = time.perf_counter()
            frame = Frame(int(k), float(source.times[k]), source.poses[k], cloud.points, cloud.point_time)
            deskew_frame(frame, *source.trajectory, deskew)
            t4 = time.perf_counter()
            seconds["read"] += t1 - t0
            seconds["deserialize"] += t2 - t1
            seconds["decode"] += t3 - t2
            seconds["deskew"] += t4 - t3
            points += len(cloud.points)
            if len(baseline) < BASELINE_FRAMES:
                baseline.append(kiss_icp_deskew_seconds(frame, *source.trajectory) / (t4 - t3))
        keyframe_seconds = sum(seconds.values())  # the baseline's own runs are outside the stages
        reader.close()
    finally:
        for cls, original in originals.items():
            cls.deserialize = original
    messages = sum(index.info["topics"][t][1] for t in [index.topic, "/tf", "/tf_static"] if t in index.info["topics"])
    return {
        "container": container,
        "mb": size / 2**20,
        "scans": len(index.stamps),
        "messages": messages,
        "scan_s": scan_seconds,
        "index_clouds": index_clouds,
        "index_peak_mb": index_peak / 2**20,
        "keyframes": len(keyframes),
        "keyframe_s": keyframe_seconds,
        "points": points / max(1, len(keyframes)),
        "stages": dict(seconds),
        "deskew_vs_kiss_icp": float(np.median(baseline)),
        "baseline_frames": len(baseline),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--beams", type=int, default=64)
    p.add_argument("--containers", nargs="+", default=list(CONTAINERS), choices=CONTAINERS)
    p.add_argument("--workdir", type=Path, default=Path("/tmp/rap-bench-recordings"))
    args = p.parse_args()
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rows = [measure(recording(args.workdir, c, args.frames, args.beams), c) for c in args.containers]

    print(f"\n{args.frames} scans, {args.beams} beams, per container (one run each, this process):\n")
    header = ["container", "MB", "msgs/s scan", "scans/s scan", "clouds deser. in scan", "scan peak MB", "keyframes",
              "keyframe scans/s", "read", "deser.", "decode", "deskew", "keyframe / scan cost"]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        per_scan_index = r["scan_s"] / r["scans"]
        per_keyframe = r["keyframe_s"] / r["keyframes"]
        stages = [f"{1000 * r['stages'][s] / r['keyframes']:.1f} ms" for s in ("read", "deserialize", "decode", "deskew")]
        print(f"| {r['container']} | {r['mb']:.0f} | {r['messages'] / r['scan_s']:.0f} | {r['scans'] / r['scan_s']:.0f} | "
              f"{r['index_clouds']} | {r['index_peak_mb']:.1f} | {r['keyframes']} | {r['keyframes'] / r['keyframe_s']:.1f} | "
              + " | ".join(stages) + f" | {per_keyframe / per_scan_index:.1f}x |")
    print(f"\ndeskew: kiss-icp's Preprocessor takes {rows[0]['deskew_vs_kiss_icp']:.1f}x the time of curate.stages.deskew "
          f"(median over {rows[0]['baseline_frames']} keyframes of {rows[0]['container']}, same points and motion)")
    print(f"mean points per keyframe: {np.mean([r['points'] for r in rows]):.0f}; target keyframe decode + deskew "
          f">= 50 scans/s; a non-keyframe costs only its share of the index pass (no deserialization)")


if __name__ == "__main__":
    main()
