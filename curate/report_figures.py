"""The report's figures: views.png, tokens.png, overlap.png and preview_<key>.png (`write_figures`).

The previews read each sample's `meta["overlap"]` (N x N view overlap) and draw the overlap-graph
edges at the run's `config.<kind>.search.eps_overlap`, so that a person sees at once whether the views of a
sample lie where they should and overlap as the graph claims.

matplotlib is imported only to draw: curate prints its summary without it, and FigureDrawer's
rap_model.warm_process helper imports FIGURE_MODULES (and draws a first figure) while the run curates,
then draws them (`draw_report_figures`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rap_model.atomic_io import atomic_write
from rap_model.warm_process import WarmProcess

from .archive import ArchiveError, Sample, SampleReader, read_manifest

if TYPE_CHECKING:
    import pandas as pd

FIGURE_MODULES = ("matplotlib.figure", "matplotlib.backends.backend_agg", "matplotlib.ticker")
PREVIEW_POINTS_PER_VIEW = 20000  # enough to show the structure; more only slows the PNG down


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
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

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
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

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
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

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
    from matplotlib import colormaps
    from matplotlib.figure import Figure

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


def draw_report_figures(report_dir: str, root: str) -> None:
    """write_figures for the curated folder `root` (its manifest as written): the call a
    rap_model.warm_process helper makes, with plain arguments."""
    samples = read_manifest(root)[0]
    with SampleReader(root) as reader:
        write_figures(report_dir, samples, reader)


class FigureDrawer:
    """The report's figures, drawn by a helper process that a run starts first (it imports matplotlib
    while the run curates); in this process instead if the helper fails, so that a crashed helper costs
    time, not figures (and an error in the samples is raised here, as without a helper)."""

    def __init__(self) -> None:
        import pandas  # noqa: F401  (the run reads its manifest with it at the end: imported before the fork, shared)

        self.helper = WarmProcess(list(FIGURE_MODULES), warm_up="rap_model.warm_process:warm_up_matplotlib")

    def draw(self, report_dir: Path, root: Path, samples: pd.DataFrame) -> None:
        failure = self.helper.call(f"{__name__}:draw_report_figures", str(report_dir), str(root))
        if failure is None:
            return
        if not failure.raised:
            print(f"curate: warning: {failure.message}; drawing the report's figures in this process",
                  file=sys.stderr, flush=True)
        with SampleReader(root) as reader:
            write_figures(report_dir, samples, reader)

    def close(self) -> None:
        self.helper.close()
