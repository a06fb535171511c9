"""The end-of-run report: a summary table (summary.txt, summary.json), and with `write_report` the
histograms and sample previews of curate.report_figures.

`stats` is the pipeline's bookkeeping:
  {"sequences": {name: {"keyframes": int, "attempts": int, "accepted": int,
                        "rejected": {reason: int},
                        "skipped_frames": [{"frame": int, "reason": str}, ...]}},
   ...any other JSON values (copied into summary.json as they are)}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rap_model.atomic_io import write_atomic

from .archive import ArchiveError, SampleReader
from .report_figures import figure_names, write_figures

if TYPE_CHECKING:
    import pandas as pd

COUNTERS = ("keyframes", "attempts", "accepted")
SKIPPED_LISTED = 20


def _check_stats(stats: dict) -> dict[str, dict]:
    sequences = stats.get("sequences") if isinstance(stats, dict) else None
    if not isinstance(sequences, dict):
        raise ArchiveError("stats: expected a dict with a 'sequences' mapping of per-sequence counters")
    for name, entry in sequences.items():
        where = f"stats.sequences[{name!r}]"
        if not isinstance(entry, dict):
            raise ArchiveError(f"{where}: expected a dict of counters")
        for counter in COUNTERS:
            if not isinstance(entry.get(counter), (int, np.integer)):
                raise ArchiveError(f"{where}.{counter}: expected an integer, got {entry.get(counter)!r}")
        rejected = entry.get("rejected")
        if not isinstance(rejected, dict) or not all(isinstance(v, (int, np.integer)) for v in rejected.values()):
            raise ArchiveError(f"{where}.rejected: expected a mapping of reason -> count")
        skipped = entry.get("skipped_frames")
        if not isinstance(skipped, list) or not all(isinstance(s, dict) and {"frame", "reason"} <= s.keys()
                                                    for s in skipped):
            raise ArchiveError(f"{where}.skipped_frames: expected a list of {{'frame', 'reason'}} entries")
    return sequences


def summarize(stats: dict) -> dict:
    """Per-sequence rows, totals, rejections by reason and the skipped frames, as JSON values."""
    sequences = _check_stats(stats)
    rows = {}
    for name, entry in sequences.items():
        rows[name] = {c: int(entry[c]) for c in COUNTERS}
        rows[name]["rejected"] = int(sum(entry["rejected"].values()))
        rows[name]["skipped"] = len(entry["skipped_frames"])
    totals = {c: sum(row[c] for row in rows.values()) for c in (*COUNTERS, "rejected", "skipped")}
    reasons: dict[str, int] = {}
    for entry in sequences.values():
        for reason, count in entry["rejected"].items():
            reasons[reason] = reasons.get(reason, 0) + int(count)
    skipped = [
        {"sequence": name, "frame": int(s["frame"]), "reason": str(s["reason"])}
        for name, entry in sequences.items()
        for s in entry["skipped_frames"]
    ]
    dropped = {name: {str(r): int(c) for r, c in entry.get("dropped_scans", {}).items() if c}
               for name, entry in sequences.items()}
    return {
        "sequences": rows,
        "totals": totals,
        "rejected_by_reason": dict(sorted(reasons.items(), key=lambda item: (-item[1], item[0]))),
        "skipped_frames": skipped,
        "dropped_scans": {name: counts for name, counts in dropped.items() if counts},
    }


def _table(header: list[str], rows: list[list]) -> list[str]:
    cells = [header] + [[str(v) for v in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    return [
        "  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths)))
        for row in cells
    ]


def format_summary(stats: dict) -> str:
    summary = summarize(stats)
    columns = [*COUNTERS, "rejected", "skipped"]
    rows = [[name] + [row[c] for c in columns] for name, row in summary["sequences"].items()]
    rows.append(["total"] + [summary["totals"][c] for c in columns])
    lines = _table(["sequence", "keyframes", "attempts", "accepted", "rejected", "skipped frames"], rows)
    reasons = summary["rejected_by_reason"]
    if reasons:
        total = sum(reasons.values())
        lines += ["", "rejections by reason"]
        lines += _table(
            ["reason", "attempts", "share"],
            [[reason, count, f"{100.0 * count / total:.1f} %"] for reason, count in reasons.items()],
        )
    skipped = summary["skipped_frames"]
    if skipped:
        lines += ["", f"skipped frames ({len(skipped)})"]
        lines += [f"  {s['sequence']} frame {s['frame']}: {s['reason']}" for s in skipped[:SKIPPED_LISTED]]
        if len(skipped) > SKIPPED_LISTED:
            lines.append(f"  ... and {len(skipped) - SKIPPED_LISTED} more (summary.json lists all)")
    for name, counts in summary["dropped_scans"].items():
        lines += ["", f"{name}: scan messages left out of the recording's frames"]
        lines += [f"  {reason.replace('_', ' ')}: {count}" for reason, count in counts.items()]
    return "\n".join(lines)


def archive_summary(samples: pd.DataFrame) -> dict:
    """What the manifest holds: counts by split and kind, views, tokens and overlap statistics."""
    if len(samples) == 0:
        return {"samples": 0, "shards": 0, "sample_bytes": 0}

    def stats_of(column: str) -> dict:
        values = samples[column].dropna()
        if len(values) == 0:
            return {}
        return {"mean": float(values.mean()), "min": float(values.min()), "max": float(values.max())}

    return {
        "samples": int(len(samples)),
        "shards": int(samples["shard"].nunique()),
        "sample_bytes": int(samples["span_size"].sum()),
        "by_split": {str(k): int(v) for k, v in samples["split"].value_counts().sort_index().items()},
        "by_kind": {str(k): int(v) for k, v in samples["kind"].value_counts().sort_index().items()},
        "views_per_sample": {str(k): int(v) for k, v in samples["n_views"].value_counts().sort_index().items()},
        "tokens_total": int(samples["n_tokens"].sum()),
        "tokens_per_sample": stats_of("n_tokens"),
        "largest_view_tokens": stats_of("max_view_tokens"),
        "overlap_min": stats_of("overlap_min"),
        "overlap_mean": stats_of("overlap_mean"),
    }


def write_report(
    out_dir: str | Path, samples: pd.DataFrame, stats: dict, reader: SampleReader, n_previews: int = 4
) -> list[Path]:
    """summary.txt, summary.json, views.png, tokens.png, overlap.png and preview_<key>.png into out_dir;
    returns the files written."""
    figures = write_figures(out_dir, samples, reader, n_previews)
    return figures + write_summary(out_dir, samples, stats, figure_names(samples, n_previews))


def write_summary(out_dir: str | Path, samples: pd.DataFrame, stats: dict, figures: list[str]) -> list[Path]:
    """summary.txt and summary.json (listing the report's `figures`) into out_dir; returns them."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    text = format_summary(stats)
    summary = {
        **{k: v for k, v in stats.items() if k != "sequences"},
        **summarize(stats),
        "archive": archive_summary(samples),
        "figures": list(figures),
    }
    write_atomic(out_dir / "summary.txt", text + "\n")
    write_atomic(out_dir / "summary.json", json.dumps(summary, indent=2, sort_keys=True) + "\n")
    return [out_dir / "summary.txt", out_dir / "summary.json"]


