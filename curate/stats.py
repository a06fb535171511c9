"""A run's bookkeeping per (dataset, sequence, kind): what was read, searched, accepted and rejected, and
where the time went; kept in the done marker, printed in the summary and drawn in the report."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SequenceStats:
    dataset: str
    sequence: str
    kind: str
    frames: int = 0
    keyframes: int = 0
    skipped_frames: dict = field(default_factory=dict)  # frame index -> reason
    targets: int = 0
    attempts: int = 0
    accepted: int = 0
    rejected: dict = field(default_factory=dict)  # reason -> attempts
    seconds: dict = field(default_factory=dict)  # stage -> seconds (summed over workers)
    wall_seconds: float = 0.0
    peak_worker_rss_mb: float = 0.0  # largest resident set of any process that did per-frame work
    dropped_scans: dict = field(default_factory=dict)  # reason -> scans left out (outside the trajectory, ...)

    @property
    def name(self) -> str:
        return f"{self.dataset}/{self.sequence}/{self.kind}"

    def report_entry(self) -> dict:
        entry = {k: v for k, v in self.__dict__.items() if k not in ("dataset", "sequence", "kind")}
        entry["skipped_frames"] = [{"frame": int(f), "reason": r} for f, r in self.skipped_frames.items()]
        return entry


def report_stats(stats: list[SequenceStats]) -> dict:
    """The run's bookkeeping in the shape `curate.report` reads."""
    return {"sequences": {s.name: s.report_entry() for s in stats}}


def add_seconds(total: dict, part: dict) -> None:
    for k, v in part.items():
        total[k] = total.get(k, 0.0) + v
