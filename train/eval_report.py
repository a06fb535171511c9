"""The paper-protocol tables of scored samples: a JSON-able summary, its markdown, and the ECDF plot.

Per method: pairwise success (%) per benchmark and their average (the paper's Table 1), multi-view
edge and graph success per dataset (its benchmark table), and the sparse-view (3 <= N <= 12) mean
RE, TE and Chamfer distance per dataset (the supplement's multi-view table).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from rap_model import __version__
from rap_model.atomic_io import write_atomic

from .evaluate import EvalConfig, MethodResult
from .protocols import PAIRWISE_CRITERIA, SampleScore


def summarize(result: MethodResult) -> dict:
    scores = result.scores
    pairwise = {}
    for criterion in PAIRWISE_CRITERIA:
        mine = [s for s in scores if s.benchmark == criterion.benchmark]
        if mine:
            pairwise[criterion.benchmark] = {"success": float(np.mean([s.pairwise_success for s in mine])),
                                             "samples": len(mine), "paper_pairs": criterion.paper_pairs,
                                             "criterion": criterion.describe()}
    multiview, sparse = {}, {}
    for dataset in sorted({s.dataset for s in scores}):
        mine = [s for s in scores if s.dataset == dataset]
        edges = np.concatenate([s.edge_success for s in mine])
        multiview[dataset] = {"edge_success": float(edges.mean()),
                              "graph_success": float(np.mean([s.edge_success.all() for s in mine])),
                              "samples": len(mine), "edges": int(len(edges))}
        few = [s for s in mine if s.sparse_view]
        if few:
            sparse[dataset] = {"re_mean_deg": float(np.mean([s.re_deg.mean() for s in few])),
                               "te_mean": float(np.mean([s.te.mean() for s in few])),
                               "chamfer_mean": float(np.mean([s.chamfer for s in few])), "samples": len(few)}
    average = float(np.mean([b["success"] for b in pairwise.values()])) if pairwise else None
    return {"method": result.method, "samples": len(scores), "seconds": result.seconds,
            "pairwise": pairwise, "pairwise_average": average, "multiview": multiview, "sparse_view": sparse}


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.2f}"


def markdown(summaries: Sequence[dict]) -> str:
    """The three tables, a row per method (pairwise, sparse view) or per method and dataset (multi-view)."""
    benchmarks = [c.benchmark for c in PAIRWISE_CRITERIA if any(c.benchmark in s["pairwise"] for s in summaries)]
    lines = []
    if benchmarks:
        criteria = {c.benchmark: c.describe() for c in PAIRWISE_CRITERIA}
        lines += ["Pairwise registration success (%); criteria: "
                  + "; ".join(f"{b} {criteria[b]}" for b in benchmarks), "",
                  "| Method | " + " | ".join(benchmarks) + " | Avg. |",
                  "|---|" + "---|" * (len(benchmarks) + 1)]
        for s in summaries:
            cells = [_percent(s["pairwise"].get(b, {}).get("success")) for b in benchmarks]
            lines.append(f"| {s['method']} | " + " | ".join(cells) + f" | {_percent(s['pairwise_average'])} |")
        counts = [str(next((s["pairwise"][b]["samples"] for s in summaries if b in s["pairwise"]), 0))
                  for b in benchmarks]
        paper = [str(next(c.paper_pairs for c in PAIRWISE_CRITERIA if c.benchmark == b)) for b in benchmarks]
        lines += [f"| pairs | " + " | ".join(counts) + " | |", "| paper's pairs | " + " | ".join(paper) + " | |", ""]
    lines += ["Multi-view registration success (%), 15 deg / 2.5 % of the registered cloud's longest axis", "",
              "| Method | Dataset | Edge | Graph | Samples | Edges |", "|---|---|---|---|---|---|"]
    for s in summaries:
        for dataset, m in s["multiview"].items():
            lines.append(f"| {s['method']} | {dataset} | {_percent(m['edge_success'])} | "
                         f"{_percent(m['graph_success'])} | {m['samples']} | {m['edges']} |")
    if any(s["sparse_view"] for s in summaries):
        lines += ["", "Sparse-view registration (3 <= N <= 12): mean RE [deg], TE [m], Chamfer distance [m]", "",
                  "| Method | Dataset | RE | TE | CD | Samples |", "|---|---|---|---|---|---|"]
        for s in summaries:
            for dataset, m in s["sparse_view"].items():
                lines.append(f"| {s['method']} | {dataset} | {m['re_mean_deg']:.2f} | {m['te_mean']:.3f} | "
                             f"{m['chamfer_mean']:.3f} | {m['samples']} |")
    lines += ["", "| Method | Samples | Registration time [s] |", "|---|---|---|"]
    lines += [f"| {s['method']} | {s['samples']} | {s['seconds']:.1f} |" for s in summaries]
    return "\n".join(lines) + "\n"


def ecdf(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sorted values, fraction of values <= each)."""
    values = np.sort(np.asarray(values, dtype=np.float64))
    return values, np.arange(1, len(values) + 1) / max(len(values), 1)


def plot_ecdf(results: Sequence[MethodResult], path: Path) -> Path:
    """ECDF over all valid edges of RE [deg] and TE / longest axis, a curve per method and dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for result in results:
        for dataset in sorted({s.dataset for s in result.scores}):
            mine: list[SampleScore] = [s for s in result.scores if s.dataset == dataset]
            for ax, values in zip(axes, (np.concatenate([s.re_deg for s in mine]),
                                         np.concatenate([s.te_norm for s in mine]))):
                ax.step(*ecdf(values), where="post", label=f"{result.method} ({dataset})")
    for ax, label, threshold in zip(axes, ("RE [deg]", "TE / longest axis of the GT cloud"), (15.0, 0.025)):
        ax.axvline(threshold, color="grey", linestyle=":", linewidth=1)
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of edges")
        ax.grid(True, alpha=0.3)
    axes[1].legend(fontsize=8)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_report(summaries: Sequence[dict], out_dir: Path, config: EvalConfig = EvalConfig()) -> tuple[Path, Path]:
    """eval.json (the software version, the config the numbers were made with, a summary per method)
    and eval.md in out_dir."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "eval.json", out_dir / "eval.md"
    record = {"software_version": __version__, "config": dataclasses.asdict(config), "methods": list(summaries)}
    write_atomic(json_path, (json.dumps(record, indent=2) + "\n").encode())
    write_atomic(md_path, markdown(summaries).encode())
    return json_path, md_path
