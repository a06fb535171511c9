"""The curated archive: what curation writes and training reads (train's only import from curate).

  sample_format.py  one sample as WebDataset members (meta.json and .npy arrays), and back
  shards.py         atomic, deterministic tar shards and the resume scan
  manifest.py       the parquet manifest: a row per sample and per shard, the run's identity
  reader.py         SampleReader: random access to samples through the manifest
  merge.py          `curate merge`: one manifest over the folders of a SLURM array's tasks
  errors.py         ArchiveError

It imports nothing from curate but curate.errors (ArchiveError is a CurationError).
"""

from .errors import ArchiveError
from .manifest import manifest_path, read_manifest, read_tables, sample_row, write_manifest
from .reader import SampleReader, UnknownKeyError
from .sample_format import Sample, decode_sample, encode_sample
from .shards import ShardWriter

__all__ = [
    "ArchiveError",
    "Sample",
    "SampleReader",
    "ShardWriter",
    "UnknownKeyError",
    "decode_sample",
    "encode_sample",
    "manifest_path",
    "read_manifest",
    "read_tables",
    "sample_row",
    "write_manifest",
]
