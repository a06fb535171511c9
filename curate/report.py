"""The end-of-run report: a summary table (summary.txt, summary.json), histograms and sample previews.

`stats` is the pipeline's bookkeeping:
  {"sequences": {name: {"keyframes": int, "attempts": int, "accepted": int,
                        "rejected": {reason: int},
                        "skipped_frames": [{"frame": int, "reason": str}, ...]}},
   ...any other JSON values (copied into summary.json as they are)}
The previews read each sample's `meta["overlap"]` (N x N view overlap) and draw the overlap-graph
edges at the run's `config.<kind>.search.eps_overlap`, so that a person sees at once whether the views of a
sample lie where they should and overlap as the graph claims.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from rap_model.atomic_io import atomic_write, write_atomic

from .archive import ArchiveError, Sample, SampleReader

COUNTERS = ("keyframes", "attempts", "accepted")
PREVIEW_POINTS_PER_VIEW = 20000  # enough to show the structure; more only slows the PNG down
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


def _eps_overlap(run_info: dict) -> dict[str, float]:
    """The overlap-graph edge threshold of each sample kind (run_info["config"] maps kind -> config)."""
    try:
        thresholds = {kind: float(c["search"]["eps_overlap"]) for kind, c in run_info["config"].items()}
    except (KeyError, TypeError, ValueError, AttributeError):
        thresholds = {}
    if not thresholds:
        raise ArchiveError("manifest run_info lacks config.<kind>.search.eps_overlap (the overlap threshold)")
    return thresholds


def _empty_note(ax) -> None:
    ax.text(0.5, 0.5, "no samples", ha="center", va="center", transform=ax.transAxes, fontsize=14, color="grey")


def _views_figure(samples: pd.DataFrame, path: Path) -> None:
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    if len(samples):
        counts = samples.groupby(["n_views", "split"]).size().unstack(fill_value=0).sort_index()
        bottom = np.zeros(len(counts))
        for split in counts.columns:
            ax.bar(counts.index, counts[split], bottom=bottom, label=str(split))
            bottom += counts[split].to_numpy()
        ax.set_xticks(counts.index)
        ax.legend(title="split")
    else:
        _empty_note(ax)
    ax.set_xlabel("views per sample")
    ax.set_ylabel("samples")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"Views per sample ({len(samples)} samples)")
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=110)


def _tokens_figure(samples: pd.DataFrame, path: Path) -> None:
    fig = Figure(figsize=(11, 4.5), layout="constrained")
    for i, (column, title) in enumerate(
        [("n_tokens", "Tokens (keypoints) per sample"), ("max_view_tokens", "Tokens of the largest view")]
    ):
        ax = fig.add_subplot(1, 2, i + 1)
        if len(samples):
            values = samples[column].to_numpy()
            ax.hist(values, bins=min(40, max(1, len(np.unique(values)))), color=f"C{i}")
            ax.axvline(values.mean(), color="k", linestyle="--", linewidth=1, label=f"mean {values.mean():.0f}")
            ax.legend()
        else:
            _empty_note(ax)
        ax.set_xlabel("tokens")
        ax.set_ylabel("samples")
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_title(title)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=110)


def _overlap_figure(samples: pd.DataFrame, eps_overlap: float, path: Path) -> None:
    fig = Figure(figsize=(7, 4.5), layout="constrained")
    ax = fig.add_subplot()
    values = {c: samples[c].dropna().to_numpy() for c in ("overlap_min", "overlap_mean")} if len(samples) else {}
    if any(len(v) for v in values.values()):
        top = max(max(v.max() for v in values.values() if len(v)), eps_overlap)
        bins = np.linspace(0.0, top * 1.02 + 1e-9, 41)
        for column, label in (("overlap_min", "least overlapping pair"), ("overlap_mean", "mean over pairs")):
            ax.hist(values[column], bins=bins, histtype="step", linewidth=1.8, label=label)
        ax.axvline(eps_overlap, color="r", linestyle="--", linewidth=1, label=f"edge threshold {eps_overlap:g}")
        ax.legend()
    else:
        _empty_note(ax)
    ax.set_xlabel("voxel IoU between two views of a sample")
    ax.set_ylabel("samples")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title("View overlap per sample")
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=110)


def _overlap_matrix(sample: Sample) -> np.ndarray:
    overlap = sample.meta.get("overlap")
    try:
        matrix = np.asarray(overlap, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = None
    if matrix is None or matrix.shape != (sample.n_views, sample.n_views):
        n = sample.n_views
        raise ArchiveError(f"sample {sample.key}: meta.json needs an 'overlap' matrix of {n}x{n} views")
    return matrix


def preview_figure(sample: Sample, eps_overlap: float, path: Path) -> None:
    """Top-down view (world x-y; source frames are z-up) of the sample's views in the world frame,
    coloured by view, with the view centres and the overlap-graph edges; beside it the overlap matrix."""
    overlap = _overlap_matrix(sample)
    views = sample.views()
    dense = sample.dense is not None
    centres = sample.poses[:, :3, 3]
    origin = centres.mean(axis=0)
    cmap = colormaps["tab10" if len(views) <= 10 else "tab20"]

    fig = Figure(figsize=(13, 6.5), layout="constrained")
    grid = fig.add_gridspec(1, 2, width_ratios=[2.1, 1])
    ax = fig.add_subplot(grid[0])
    world, colour = [], []
    for i, view in enumerate(views):
        points = view.dense if dense else view.keypoints
        points = points[:: max(1, len(points) // PREVIEW_POINTS_PER_VIEW)]
        world.append(points.astype(np.float64) @ view.pose[:3, :3].T + view.pose[:3, 3] - origin)
        colour.append(np.repeat([cmap(i % cmap.N)], len(points), axis=0))
    # One scatter in a fixed random order, so that no view hides under the ones drawn after it.
    order = np.random.default_rng(0).permutation(sum(len(w) for w in world))
    world, colour = np.concatenate(world)[order], np.concatenate(colour)[order]
    ax.scatter(world[:, 0], world[:, 1], s=1.0 if dense else 5.0, c=colour, alpha=0.6, linewidths=0, rasterized=True)
    top = max(overlap[~np.eye(len(views), dtype=bool)].max(), eps_overlap) if len(views) > 1 else 1.0
    xy = centres[:, :2] - origin[:2]
    for i in range(len(views)):
        for j in range(i + 1, len(views)):
            if overlap[i, j] >= eps_overlap:
                ax.plot(*xy[[i, j]].T, color="k", linewidth=0.6 + 2.4 * overlap[i, j] / top, alpha=0.6, zorder=3)
    for i in range(len(views)):
        ax.scatter(*xy[i], s=160, color=cmap(i % cmap.N), edgecolors="k", linewidths=1.2, zorder=4)
        ax.annotate(str(i), xy[i], ha="center", va="center", fontsize=8, fontweight="bold", zorder=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (world, centred on the views)")
    ax.set_ylabel("y [m]")
    meta = sample.meta
    ax.set_title(
        f"{sample.key}: {meta.get('kind', '?')}, {sample.n_views} views, {sample.n_tokens} keypoints; "
        f"{'dense points' if dense else 'keypoints'} shown",
        fontsize=10,
    )

    ax_matrix = fig.add_subplot(grid[1])
    shown = overlap.copy()
    np.fill_diagonal(shown, np.nan)
    image = ax_matrix.imshow(shown, cmap="viridis", vmin=0.0, vmax=top)
    fig.colorbar(image, ax=ax_matrix, shrink=0.7, label="voxel IoU")
    if len(views) <= 12:
        for i in range(len(views)):
            for j in range(len(views)):
                if i != j:
                    edge = overlap[i, j] >= eps_overlap
                    ax_matrix.text(j, i, f"{overlap[i, j]:.3f}", ha="center", va="center", fontsize=7,
                                   color="w" if overlap[i, j] < 0.6 * top else "k",
                                   fontweight="bold" if edge else "normal")
    ax_matrix.set_xticks(range(len(views)))
    ax_matrix.set_yticks(range(len(views)))
    ax_matrix.set_title(f"overlap (bold: edge, IoU >= {eps_overlap:g})", fontsize=10)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=100)


def _preview_keys(samples: pd.DataFrame, n_previews: int) -> list[str]:
    """Evenly spread over the manifest, so the previews are not all from the start of one sequence."""
    if len(samples) == 0 or n_previews <= 0:
        return []
    positions = np.unique(np.linspace(0, len(samples) - 1, min(n_previews, len(samples))).round().astype(int))
    return [str(samples["key"].iloc[p]) for p in positions]


def write_report(
    out_dir: str | Path, samples: pd.DataFrame, stats: dict, reader: SampleReader, n_previews: int = 4
) -> list[Path]:
    """summary.txt, summary.json, views.png, tokens.png, overlap.png and preview_<key>.png into out_dir;
    returns the files written."""
    figures = write_figures(out_dir, samples, reader, n_previews)
    return figures + write_summary(out_dir, samples, stats, figure_names(samples, n_previews))


def figure_names(samples: pd.DataFrame, n_previews: int = 4) -> list[str]:
    """The PNGs write_figures makes, known before they are drawn (summary.json lists them)."""
    return ["views.png", "tokens.png", "overlap.png"] + [f"preview_{key}.png" for key in _preview_keys(samples, n_previews)]


def write_figures(out_dir: str | Path, samples: pd.DataFrame, reader: SampleReader, n_previews: int = 4) -> list[Path]:
    """views.png, tokens.png, overlap.png and preview_<key>.png into out_dir (the slow part of the
    report: curate draws them after it has printed the summary); returns the files written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    eps_overlap = _eps_overlap(reader.run_info)
    written = []
    for name, draw in (
        ("views.png", lambda p: _views_figure(samples, p)),
        ("tokens.png", lambda p: _tokens_figure(samples, p)),
        ("overlap.png", lambda p: _overlap_figure(samples, min(eps_overlap.values()), p)),
    ):
        draw(out_dir / name)
        written.append(out_dir / name)
    for key in _preview_keys(samples, n_previews):
        path = out_dir / f"preview_{key}.png"
        sample = reader.open(key)
        preview_figure(sample, eps_overlap.get(sample.meta.get("kind"), min(eps_overlap.values())), path)
        written.append(path)
    return written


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
