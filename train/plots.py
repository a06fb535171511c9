"""Loss curves of a run, from its metrics.jsonl (`loss_curves`), and their plot (`plot_loss_curves`,
the run's loss_curves.png, drawn by the trainer itself at the end: a helper process forked from a
training rank would inherit its process-group sockets and could keep a dead rank's peers waiting)."""

from __future__ import annotations

from pathlib import Path

from rap_model.atomic_io import atomic_write

from .runlog import read_metrics


def loss_curves(records: list[dict]) -> dict[str, dict[int, float]]:
    """{"train": {step: loss}, "val": {step: loss}}; a step recorded twice (a resumed run) keeps the last."""
    curves: dict[str, dict[int, float]] = {"train": {}, "val": {}}
    for record in records:
        if record["kind"] in curves and record.get("loss") is not None:
            curves[record["kind"]][int(record["step"])] = float(record["loss"])
    return curves


def plot_loss_curves(metrics_path: str | Path, png_path: str | Path) -> Path | None:
    """Train and validation loss against the step, from metrics.jsonl; None when there is nothing to plot."""
    curves = loss_curves(read_metrics(metrics_path))
    if not curves["train"] and not curves["val"]:
        return None
    from matplotlib.figure import Figure  # not pyplot: no global figure state, no GUI backend to choose

    figure = Figure(figsize=(8, 4.5), layout="tight")
    axes = figure.add_subplot()
    for name, style in (("train", "-"), ("val", "o-")):
        if curves[name]:
            steps = sorted(curves[name])
            axes.plot(steps, [curves[name][s] for s in steps], style, label=name, markersize=3)
    axes.set_xlabel("optimizer step")
    axes.set_ylabel("flow-matching loss")
    axes.set_yscale("log")
    axes.grid(True, alpha=0.3)
    axes.legend()
    with atomic_write(Path(png_path)) as handle:
        figure.savefig(handle, format="png", dpi=120)
    return Path(png_path)

