"""`curate merge`: one manifest over the output folders of a curation job array.

    curate merge OUT TASK_DIR [TASK_DIR ...]     (or a quoted glob: curate merge OUT 'OUT/tasks/*')

Each array task curates its sequence into its own folder (slurm/curate.sbatch: OUT/tasks/SEQ); the merge
writes OUT/manifest.parquet, shards.parquet and run.json with every shard path rebased to OUT, so
SampleReader(OUT) opens the samples of all tasks where their shards lie. The shards are not copied.
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

from ..errors import CurationError
from .manifest import MANIFEST_FILE, manifest_path, merge_manifests, read_tables


def merge_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="curate merge",
                                description="Merge the manifests of a curation job array's tasks into one.")
    p.add_argument("out", type=Path, metavar="OUT",
                   help="folder for the merged manifest.parquet, shards.parquet and run.json")
    p.add_argument("inputs", nargs="+", metavar="TASK_DIR",
                   help="task output folders or their manifest.parquet files; a glob pattern is expanded here "
                        "(quote it to have it expanded when the merge runs)")
    return p


def expand_inputs(inputs: list[str]) -> list[Path]:
    """The task folders named by `inputs`: glob patterns expanded (sorted), literal paths kept in order."""
    paths: list[Path] = []
    for item in inputs:
        if glob.has_magic(item) and not Path(item).exists():
            matches = sorted(glob.glob(item))
            if not matches:
                raise CurationError(f"curate merge: {item} matches nothing")
            paths.extend(Path(m) for m in matches)
        else:
            paths.append(Path(item))
    return paths


def check_inputs(paths: list[Path], out: Path) -> list[Path]:
    """Each input's manifest.parquet; refuses a missing one (an unfinished task), the output itself and repeats."""
    output = (out / MANIFEST_FILE).resolve()
    manifests: list[Path] = []
    seen: set[Path] = set()
    for path in paths:
        if not path.exists():
            raise CurationError(f"curate merge: {path} does not exist")
        manifest = manifest_path(path)
        if not manifest.is_file():
            raise CurationError(f"curate merge: {path} has no {MANIFEST_FILE} (has this array task finished?)")
        resolved = manifest.resolve()
        if resolved == output:
            raise CurationError(f"curate merge: {path} is the merge output {out}")
        if resolved in seen:
            raise CurationError(f"curate merge: {path} is given twice")
        seen.add(resolved)
        manifests.append(manifest)
    return manifests


def merge_main(argv: list[str]) -> int:
    """Run `curate merge`; bad input raises CurationError (the curate CLI prints it and exits 2)."""
    args = merge_parser().parse_args(argv)
    manifests = check_inputs(expand_inputs(args.inputs), args.out)
    merged = merge_manifests(manifests, args.out)
    samples, shards, _ = read_tables(merged, sample_columns=["key", "sequence"])
    sequences = sorted(set(samples.column("sequence").to_pylist()))
    print(f"merged {len(manifests)} manifests: {samples.num_rows} samples in {shards.num_rows} shards "
          f"(sequences {', '.join(sequences) or 'none'}) into {merged}")
    return 0
