"""`curate`: recordings to sharded multi-view registration samples.

    curate --dataset kitti --root PATH --out PATH [--sequences 00 05] [--kind scan|submap|both]
           [--workers N] [--seed S] [--config FILE] [--set KEY=VALUE ...] [--on-error fail|skip]
    curate --dataset folder --root SCANS --poses poses.txt --out PATH [--times FILE] [--name NAME]
           (a folder of .pcd/.ply/.bin/.npy scans, or a folder of such folders; see curate/sources/folder.py)
    curate --dataset rosbag|mcap --root RECORDING --out PATH [--topic T] [--pose-source auto|tf|topic|file|kiss-icp]
    curate synth --out DIR [--frames N] [--seed S] [--sequences 00 01] [--distorted]
    curate synth --container rosbag1|ros2-sqlite3|ros2-mcap|mcap --out PATH [--layout NAME] [--stamp-at end|start]
                 [--organized] [--split-every N] (one sequence as a robot recording; see curate/synth/bags.py)
    curate inspect OUT [--key KEY]
    curate verify OUT (every shard's sha256, every sample's byte range and members, the manifest's checksum)
    curate merge OUT TASK_DIR... (one manifest over the folders of SLURM array tasks; see slurm/README.md)
    curate export OUT --format rap-folder|rap-hdf5 --to DIR [--frame world|view]  (RAP's data layout)
    curate --source rap --root DIR --out OUT   (a RAP data root read back as a curated dataset)
"""

from __future__ import annotations

import argparse
import errno
import re
import sys
from pathlib import Path

from .config import KINDS, build_config, for_kind, load_yaml_overrides, parse_assignments
from .errors import CurationError

DATASET_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")

def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _workers(text: str) -> int | str:
    return "auto" if text == "auto" else _positive(text)


def curate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="curate", description="Curate multi-view registration samples from recordings.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="examples:\n"
               "  curate --dataset kitti --root /data/kitti/dataset --out OUT\n"
               "  curate --dataset folder --root SCANS --poses poses.txt --out OUT   # your own scans\n"
               "  curate --dataset rosbag --root run.bag --out OUT --topic /points\n"
               "`curate synth --help` writes the embedded synthetic recording; `curate inspect OUT` summarizes one.")
    p.add_argument("--dataset", default="kitti",
                   help="dataset preset from manifests/datasets.yaml (kitti, folder, rosbag, mcap, synthetic, ...)")
    p.add_argument("--name", default=None,
                   help="dataset name recorded in the samples and their keys (default: the --dataset preset's)")
    p.add_argument("--source", default=None,
                   help="recording reader when it differs from the dataset preset's: kitti | folder | rosbag | mcap | "
                        "tum | redwood | 3dmatch-rgbd | scannet | modelnet")
    p.add_argument("--root", required=True, type=Path,
                   help="recording root (KITTI: the dataset/ folder; folder: one folder of scans or a folder of them)")
    p.add_argument("--out", required=True, type=Path, help="output folder (shards, manifest, report)")
    p.add_argument("--sequences", nargs="+", default=None, help="sequences to curate (default: all)")
    p.add_argument("--kind", choices=[*KINDS, "both"], default="scan")
    p.add_argument("--workers", type=_workers, default="auto", help="worker processes, >= 1 or auto (default: one, growing to all cores once the job is "
                        "long enough to repay starting them)")
    p.add_argument("--threads-per-worker", type=_positive, default=1)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--config", type=Path, default=None, help="YAML file of config overrides")
    p.add_argument("--set", dest="assignments", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. --set search.d_max=50 or --set submap.search.f_max=20 (repeatable)")
    p.add_argument("--poses", default=None,
                   help="poses file of one sequence: KITTI 3x4 rows or 4x4 matrices (.txt or .npy; one per scan), "
                        "or TUM (matched to the scans by time)")
    p.add_argument("--times", default=None,
                   help="frame times, one per scan and line (folder sources; optional: also taken from times.txt or "
                        "from scans named by their timestamps)")
    add_source_options(p)
    p.add_argument("--descriptor", default=None,
                   help="local descriptor: minispinnet (default; RAP's 32-d, packaged 3DMatch weights, needs torch) | "
                        "fpfh (33-d, quick runs)")
    p.add_argument("--descriptor-weights", default=None,
                   help="MiniSpinNet weights file (BUFFER / BUFFER-X / RAP .pth or .safetensors) instead of the "
                        "packaged ones; 'random' for an untrained network")
    p.add_argument("--on-error", choices=["fail", "skip"], default="fail",
                   help="bad frames: stop with an error (default) or skip them and count them in the summary")
    p.add_argument("--keep-cache", action="store_true",
                   help="keep the per-keyframe cache and the submap view cache after a sequence is done")
    p.add_argument("--no-view-cache", action="store_true",
                   help="describe every submap view of every sample (the samples are the same; only slower)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _source_options() -> list:
    """Every registered source type's options, once each (types may share theirs, as rosbag and mcap do)."""
    from .sources import SOURCE_TYPES

    return list({option.flag: option for t in SOURCE_TYPES.values() for option in t.options}.values())


def _dest(option) -> str:
    return "recording_" + option.key


def add_source_options(p: argparse.ArgumentParser) -> None:
    from .sources import SOURCE_TYPES

    groups: dict[tuple, list[str]] = {}
    for source in SOURCE_TYPES.values():
        if source.options:
            groups.setdefault(source.options, []).append(source.name)
    for options, names in groups.items():
        group = p.add_argument_group(f"--source {' | '.join(names)}")
        for option in options:
            extra = {"nargs": option.nargs} if option.nargs else {}
            if option.type is not None:
                extra["type"] = option.type
            group.add_argument(option.flag, dest=_dest(option), default=None, choices=option.choices, help=option.help,
                               metavar=option.metavar or (None if option.choices else option.key.upper()), **extra)


def synth_parser() -> argparse.ArgumentParser:
    from .synth.bags import CONTAINERS, STAMP_AT

    p = argparse.ArgumentParser(prog="curate synth", description="Write the synthetic LiDAR recording (KITTI or folder "
                                "layout; with --container a ROS bag or MCAP).")
    p.add_argument("--out", required=True, type=Path,
                   help="output folder; with --container the recording itself (.bag file, ROS2 bag folder or .mcap file)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default 200; --indoor: 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sequences", nargs="+", default=None,
                   help="sequences to write (default 00 01; the synthetic preset validates on 01); one with --container (default 00)")
    p.add_argument("--distorted", action="store_true",
                   help="write the variant with per-point time and real motion distortion (folder layout, PLY with a t field; with --container: clouds with per-point time) with its undistorted truth, instead of the KITTI layout")
    p.add_argument("--indoor", action="store_true",
                   help="write the indoor recording instead: a procedural room seen by a moving depth camera, in the "
                        "TUM RGB-D layout with its true poses (curate.synth.indoor; one sequence, default 'room')")
    p.add_argument("--container", choices=CONTAINERS, default=None,
                   help="write one sequence as a robot recording (PointCloud2, /tf, /tf_static, odometry) in this container")
    p.add_argument("--layout", default=None, help="PointCloud2 field layout of the clouds (--container; default velodyne; see curate.sources.bags.pointcloud2.DRIVER_LAYOUTS)")
    p.add_argument("--stamp-at", choices=STAMP_AT, default=None, help="cloud header stamp at the sweep end (default) or start (--container)")
    p.add_argument("--organized", action="store_true", help="organized clouds, height = beams, NaN for missing returns (--container)")
    p.add_argument("--split-every", type=int, default=None, help="rosbag1: a new bag part every N scans, like rosbag record --split")
    return p


def _run_synth_indoor(args) -> int:
    from .synth.indoor import write_indoor

    if args.container is not None or args.distorted:
        raise CurationError("synth --indoor writes the TUM RGB-D layout: --container and --distorted do not apply")
    sequences = args.sequences or ["room"]
    if len(sequences) != 1:
        raise CurationError(f"synth --indoor writes one sequence (got {' '.join(sequences)})")
    info = write_indoor(args.out, frames=60 if args.frames is None else args.frames, seed=args.seed, sequence=sequences[0])
    k = info["intrinsics"]
    print(f"wrote indoor recording {args.out / sequences[0]} ({info['frames']} depth frames, TUM layout); curate it with "
          f"--dataset rgbd --source tum --intrinsics {k['fx']} {k['fy']} {k['cx']} {k['cy']}")
    return 0


def inspect_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="curate inspect", description="Summarize a curated folder, or one sample.")
    p.add_argument("out", type=Path, help="a curated output folder (or its manifest.parquet)")
    p.add_argument("--key", default=None, help="print one sample's views, poses and overlap")
    return p


def _configs(args) -> dict:
    kinds = list(KINDS) if args.kind == "both" else [args.kind]
    configs = {}
    for kind in kinds:
        layers = []
        if args.config is not None:
            layers.append((str(args.config), load_yaml_overrides(args.config, kind)))
        flags: dict = {}
        if args.seed is not None:
            flags["seed"] = args.seed
        if args.name is not None:
            flags["dataset"] = args.name
        if args.descriptor is not None:
            flags.setdefault("descriptor", {})["name"] = args.descriptor
        if args.descriptor_weights is not None:
            flags.setdefault("descriptor", {})["weights"] = args.descriptor_weights
        recording = {"source": args.source} | {option.key: getattr(args, _dest(option)) for option in _source_options()}
        recording = {k: v for k, v in recording.items() if v is not None}
        if recording:
            flags["recording"] = recording
        layers.append(("command line", flags))
        layers.append(("--set", for_kind(parse_assignments(args.assignments), kind)))
        configs[kind] = build_config(args.dataset, kind, *layers)
    return configs


def run_curate(argv: list[str]) -> int:
    from .pipeline import CurationPipeline, RunOptions
    from .stats import report_stats
    from .report import format_summary
    from .sources import SourceSpec, list_sequences, source_type_of

    args = curate_parser().parse_args(argv)
    if args.name is not None and not DATASET_NAME.fullmatch(args.name):
        raise CurationError(f"--name {args.name!r}: use letters, digits, '-' and '_' (it names shards and keys)")
    configs = _configs(args)
    source_type = source_type_of(args.dataset, next(iter(configs.values())).recording.source)
    available = list_sequences(source_type, args.root)
    sequences = args.sequences or available
    unknown = [s for s in sequences if s not in available]
    if unknown:
        raise CurationError(f"{args.root}: unknown sequence {unknown[0]!r}; available: {', '.join(available) or 'none'}")
    if args.poses is not None and len(sequences) != 1:
        raise CurationError("--poses gives the poses of one sequence: name it with --sequences")
    point_time = any(c.deskew.mode != "off" for c in configs.values())
    specs = [SourceSpec(args.name or args.dataset, source_type, str(args.root), s, args.poses, args.times,
                        point_time=point_time) for s in sequences]
    options = RunOptions(out=args.out, workers=args.workers, threads_per_worker=args.threads_per_worker,
                         on_error=args.on_error, keep_cache=args.keep_cache, progress=not args.no_progress,
                         view_cache=not args.no_view_cache)
    pipeline = CurationPipeline(configs, options)

    def print_summary(stats) -> None:  # before the report's figures, the slow part of the report
        print(format_summary(report_stats(stats)))
        if pipeline.repairs:
            print(f"\nfound damaged and repaired ({len(pipeline.repairs)}):")
            print("\n".join(f"  {line}" for line in pipeline.repairs))
        print(f"wrote {args.out}/manifest.parquet and shards in {args.out}/shards; drawing the report's figures",
              flush=True)

    pipeline.run(specs, on_written=print_summary)
    print(f"report in {args.out}/report")
    return 0


def run_synth(argv: list[str]) -> int:
    from .synth.bags import BagContent, write_synthetic_bag
    from .synth.layouts import write_synthetic

    args = synth_parser().parse_args(argv)
    if args.indoor:
        return _run_synth_indoor(args)
    args.frames = 200 if args.frames is None else args.frames
    given = {key: value for key, value in [("layout", args.layout), ("stamp_at", args.stamp_at),
                                           ("organized", args.organized or None)] if value is not None}
    if args.container is None:
        if given or args.split_every is not None:
            raise CurationError("synth: --layout, --stamp-at, --organized and --split-every only apply with --container")
        info = write_synthetic(args.out, frames=args.frames, seed=args.seed, sequences=tuple(args.sequences or ("00", "01")),
                               distorted=args.distorted)
        print(f"wrote synthetic recording to {args.out}: {info}")
        return 0
    sequences = args.sequences or ["00"]
    if len(sequences) != 1:
        raise CurationError(f"synth: --container writes one sequence per recording (got {' '.join(sequences)})")
    content = BagContent(**given)
    info = write_synthetic_bag(args.out, args.container, frames=args.frames, seed=args.seed, sequence=sequences[0],
                               distorted=args.distorted, content=content, split_every=args.split_every)
    counts = ", ".join(f"{topic} {n}" for topic, n in info["counts"].items())
    print(f"wrote {args.container} recording {', '.join(map(str, info['files']))} ({counts}); "
          f"truth in {info['truth_points']}")
    return 0


def run_inspect(argv: list[str]) -> int:
    import json

    import numpy as np

    from .archive import SampleReader, read_manifest

    args = inspect_parser().parse_args(argv)
    samples, shards, run_info = read_manifest(args.out)
    if args.key is None:
        print(f"{args.out}: {len(samples)} samples in {len(shards)} shards, curate {run_info.get('version')}, "
              f"seed {run_info.get('seed')}")
        if len(samples):
            table = samples.groupby(["dataset", "sequence", "kind", "split"]).agg(
                samples=("key", "size"), views=("n_views", "mean"), tokens=("n_tokens", "mean"),
                largest_view=("max_view_tokens", "max"), overlap_min=("overlap_min", "min"))
            print(table.round(3).to_string())
        return 0
    with SampleReader(args.out) as reader:
        sample = reader.open(args.key)
    print(f"{sample.key}: {sample.n_views} views, {sample.n_tokens} keypoints, features {sample.features.shape[1]}-d "
          f"({sample.meta['descriptor']['name']})")
    for i, (view, pose) in enumerate(zip(sample.meta["views"], sample.poses)):
        print(f"  view {i}: frames {view['frames'][0]}..{view['frames'][-1]} ({len(view['frames'])}), "
              f"{int(sample.view_sizes[i])} keypoints, position {np.round(pose[:3, 3], 2).tolist()}")
    print("  overlap (voxel IoU):")
    print("    " + np.array2string(np.array(sample.meta["overlap"]), precision=3, prefix="    "))
    print("  params: " + json.dumps(sample.meta["params"], sort_keys=True))
    return 0


def _asks_for_rap_source(argv: list[str]) -> bool:
    from .rap_format import is_rap_source
    return is_rap_source(argv)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] == "synth":
            return run_synth(argv[1:])
        if argv and argv[0] == "inspect":
            return run_inspect(argv[1:])
        if argv and argv[0] == "verify":
            from .archive.verify import verify_main

            return verify_main(argv[1:])
        if argv and argv[0] == "export":  # curated samples -> RAP's training-data layout (curate/rap_format.py)
            from .rap_format import export_main
            return export_main(argv[1:])
        if _asks_for_rap_source(argv):  # a RAP data root holds samples already: no frames to search
            from .rap_format import import_main
            return import_main(argv)
        if argv and argv[0] == "merge":
            from .archive.merge import merge_main

            return merge_main(argv[1:])
        return run_curate(argv)
    except CurationError as e:
        print(f"curate: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk is bad input too: one line, exit 2 (what was written stays intact)
        from rap_model.atomic_io import disk_full_error

        full = e if e.errno == errno.ENOSPC and "no space left on" in str(e) else (
            disk_full_error(e, Path(e.filename)) if e.filename else None)
        if full is None:
            raise
        print(f"curate: error: {full}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("curate: interrupted; re-run the same command to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
