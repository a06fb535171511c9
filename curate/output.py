"""The output folder: every path curate writes under OUT, and the writes themselves (all atomic,
rap_model.atomic_io), so no other module builds a path into OUT or a temporary by hand.

    OUT/curate.yaml   resolved configs per kind, their fingerprints, version (a different config is refused)
    OUT/shards/       WebDataset shards + sidecars (curate.archive.shards)
    OUT/state/        per (dataset, sequence, kind) prefix: the search result and the done marker; indexes;
                      views/: submap views' keypoints and descriptors of running sequences (stages.view_cache)
    OUT/cache/        per-keyframe products of running sequences (curate.stages.keyframe_store)
    OUT/report/       summary and PNGs (curate.report)
    OUT/quarantine/   shards (and sidecars) that did not verify, moved aside, never deleted (their samples are rebuilt)
    OUT/manifest.parquet, OUT/shards.parquet, OUT/run.json, OUT/manifest.sha256 (curate.archive.manifest)
    OUT/.lock         "PID HOST" of the run writing the folder, locked with fcntl.flock for the run (lock())

One writer per folder: a second run on a locked folder stops with "OUT is being written by pid N on
HOST" (exit 2). The kernel drops the flock when its process dies however it dies, so the lock of a
killed run is taken over by the next one, with a warning naming the dead run.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import socket
import sys
import unicodedata
import zlib
from pathlib import Path

import yaml

from rap_model.atomic_io import write_atomic

from . import __version__
from .archive.sample_format import json_default
from .config import CurateConfig
from .errors import CurationError


_SAFE_NAME = re.compile(r"[A-Za-z0-9_-]+")


def safe_name(name: str) -> str:
    """`name` where it is letters, digits, '_' and '-' only (what shard names and sample keys allow), else
    an ASCII slug of it plus the crc32 of the name (distinct names stay distinct): "00 séq ü" ->
    "00-seq-u-1a2b3c4d". Samples' meta and the manifest keep the name itself."""
    if _SAFE_NAME.fullmatch(name):
        return name
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode()
    slug = re.sub(r"[^A-Za-z0-9_-]+", "-", ascii_name).strip("-") or "seq"
    return f"{slug}-{zlib.crc32(name.encode()):08x}"


def shard_prefix(dataset: str, sequence: str, kind: str) -> str:
    return f"{dataset}-{safe_name(sequence)}-{kind}"


class OutputFolder:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.shards = self.root / "shards"
        self.state = self.root / "state"
        self.cache = self.root / "cache"
        self.report = self.root / "report"
        self.quarantine = self.root / "quarantine"
        self.config_file = self.root / "curate.yaml"

    def lock(self) -> None:
        """Take OUT/.lock for this process (held until release() or exit); CurationError if another
        run holds it."""
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / ".lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.pread(fd, 256, 0).decode(errors="replace").split()
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EACCES):
                raise CurationError(f"{path}: cannot lock the output folder ({e.strerror})") from None
            who = f"pid {holder[0]} on {holder[1]}" if len(holder) >= 2 else "another process"
            raise CurationError(f"{self.root} is being written by {who}; wait for it to finish or use another --out") from None
        previous = os.pread(fd, 256, 0).decode(errors="replace").split()
        if len(previous) >= 2:
            print(f"curate: warning: {path}: taking over the lock of pid {previous[0]} on {previous[1]}, which ended "
                  f"without releasing it (killed?); its unfinished shards are discarded and redone", file=sys.stderr)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        self._lock_fd = fd

    def release(self) -> None:
        """Give OUT/.lock back (emptied: a lock file with a holder in it means a run that did not end)."""
        fd = getattr(self, "_lock_fd", None)
        if fd is not None:
            os.ftruncate(fd, 0)
            os.close(fd)
            self._lock_fd = None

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

    def clear_done(self, prefix: str) -> None:
        """Mark (prefix) as unfinished, so that its missing samples are curated again."""
        self.state_file(prefix, "done").unlink(missing_ok=True)

    def keyframe_store(self, dataset: str, sequence: str, config: CurateConfig) -> Path:
        """The per-keyframe products' folder; it depends only on what changes them, so kinds share it."""
        parts = json.dumps([config.deskew.__dict__, config.features.voxel_size,
                            config.search.overlap_voxel(config.features.voxel_size)]
                           + ([] if config.search.overlap_points is None else [config.search.overlap_points]),
                           sort_keys=True)
        return self.cache / f"{dataset}-{safe_name(sequence)}-{zlib.crc32(parts.encode()):08x}"

    def view_cache(self, dataset: str, sequence: str, config: CurateConfig, descriptor_identity: dict) -> Path:
        """The submap views' feature folder: named by everything that changes a view's keypoints and
        descriptors besides its keyframes (recording, deskew, features, descriptor with its weights, seed)."""
        parts = json.dumps({"recording": config.recording.__dict__, "deskew": config.deskew.__dict__,
                            "features": config.features.to_dict(), "descriptor": config.descriptor.__dict__,
                            "identity": descriptor_identity, "seed": config.seed, "kind": config.kind},
                           sort_keys=True, default=str)
        digest = hashlib.sha256(parts.encode()).hexdigest()[:16]
        return self.state / "views" / f"{dataset}-{safe_name(sequence)}-{digest}"
