"""The output folder: every path curate writes under OUT, and the writes themselves (all atomic,
rap_model.atomic_io), so no other module builds a path into OUT or a temporary by hand.

    OUT/curate.yaml   resolved configs per kind, their fingerprints, version (a different config is refused)
    OUT/shards/       WebDataset shards + sidecars (curate.archive.shards)
    OUT/state/        per (dataset, sequence, kind) prefix: the search result and the done marker; indexes
    OUT/cache/        per-keyframe products of running sequences (curate.stages.keyframe_store)
    OUT/report/       summary and PNGs (curate.report)
    OUT/manifest.parquet, OUT/shards.parquet, OUT/run.json (curate.archive.manifest)
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import yaml

from rap_model.atomic_io import write_atomic

from . import __version__
from .archive.sample_format import json_default
from .config import CurateConfig
from .errors import CurationError


def shard_prefix(dataset: str, sequence: str, kind: str) -> str:
    return f"{dataset}-{sequence}-{kind}"


class OutputFolder:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.shards = self.root / "shards"
        self.state = self.root / "state"
        self.cache = self.root / "cache"
        self.report = self.root / "report"
        self.config_file = self.root / "curate.yaml"

    def claim(self, configs: dict[str, CurateConfig]) -> None:
        """Record the run's configs; refuse a folder made with another config of the same kind."""
        self.root.mkdir(parents=True, exist_ok=True)
        record = {
            "version": __version__,
            "fingerprints": {kind: c.fingerprint() for kind, c in configs.items()},
            "configs": {kind: c.to_dict() for kind, c in configs.items()},
        }
        if self.config_file.exists():
            previous = yaml.safe_load(self.config_file.read_text()) or {}
            for kind, fingerprint in record["fingerprints"].items():
                old = previous.get("fingerprints", {}).get(kind)
                if old is not None and old != fingerprint:
                    raise CurationError(
                        f"{self.config_file}: this output folder was made with a different {kind} config "
                        f"(fingerprint {old}, now {fingerprint}); use a new --out or the same config"
                    )
            record["fingerprints"] = {**previous.get("fingerprints", {}), **record["fingerprints"]}
            record["configs"] = {**previous.get("configs", {}), **record["configs"]}
        write_atomic(self.config_file, yaml.safe_dump(record, sort_keys=False))

    def state_file(self, prefix: str, what: str) -> Path:
        return self.state / f"{prefix}.{what}.json"

    def read_state(self, prefix: str, what: str) -> dict | None:
        path = self.state_file(prefix, what)
        return json.loads(path.read_text()) if path.exists() else None

    def write_state(self, prefix: str, what: str, data: dict) -> None:
        self.state.mkdir(parents=True, exist_ok=True)
        write_atomic(self.state_file(prefix, what), json.dumps(data, indent=1, default=json_default))

    def is_done(self, prefix: str) -> bool:
        return self.state_file(prefix, "done").exists()

    def keyframe_store(self, dataset: str, sequence: str, config: CurateConfig) -> Path:
        """The per-keyframe products' folder; it depends only on what changes them, so kinds share it."""
        parts = json.dumps([config.deskew.__dict__, config.features.voxel_size,
                            config.search.overlap_voxel(config.features.voxel_size)], sort_keys=True)
        return self.cache / f"{dataset}-{sequence}-{zlib.crc32(parts.encode()):08x}"
