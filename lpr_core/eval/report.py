"""What `lpr eval` writes: DIR/results.md (method x dataset table), DIR/results.json (every figure and curve),
DIR/pr_<dataset>.png (loop-closure PR curves) and DIR/recall_at_n_<dataset>.png (retrieval AR@N curves)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from lpr_core.eval.runner import EvalResults, Figures, describe_short
from lpr_core.files import atomic_write, atomic_write_text

COLUMNS = ("method", "dataset", "F1max", "R@1", "R@1 reverse", "separation", "AR@1", "AR@1%", "ms/scan", "note")


def _cell(value: float | None, digits: int = 3) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def markdown(results: EvalResults) -> str:
    """The comparison table with the protocol it was measured by."""
    c = results.config
    radii = [f"{m:g}" for m in c.retrieval_radii[1:]]
    columns = (*COLUMNS[:8], *(f"AR@1 / AR@1% ({m} m)" for m in radii), *COLUMNS[8:])
    lines = [
        "# lpr eval",
        "",
        f"Command: `{results.command}`" if results.command else "",
        "",
        f"Loop closure (LoGG3D-Net protocol): top-1 among scans older than {c.exclusion_window_s:g} s, true within "
        f"{c.tp_m:g} m, false beyond {c.fp_m:g} m; F1max and R@1 (share of revisits whose top-1 is true) are means over "
        "the sequences with revisits; R@1 reverse: the same for revisits driven the other way (more than 90 degrees from "
        "the nearest earlier visit); separation: the probability that a true top-1 match lies nearer than a false one "
        "(1: a distance threshold separates them, 0.5: chance, below: the false ones are nearer). Retrieval (PointNetVLAD "
        "protocol): true within "
        f"{c.retrieval_m:g} m; AR@1 and AR@1% over the queries with a true match"
        + "".join(f"; AR@1 / AR@1% ({m:g} m): the same within {m:g} m" for m in c.retrieval_radii[1:])
        + ". ms/scan: preprocessing + descriptor "
        "at batch 1 (median); MapClosures: KISS-ICP odometry, local maps and matching, per scan.",
        "",
        "| dataset | sequences | retrieval |",
        "|---|---|---|",
        *(f"| {d.label} | {'; '.join(describe_short(s) for s in d.sequences)} | {d.retrieval_mode} |" for d in results.datasets),
        "",
        "| " + " | ".join(columns) + " |",
        "|" + "---|" * len(columns),
    ]
    for f in results.figures:
        within = tuple(" / ".join(_cell(v) for v in f.ar1_at_m.get(m, (None, None))) for m in radii)
        row = (f.method, f.dataset, _cell(f.f1_max), _cell(f.recall_at_1), _cell(f.reverse_recall_at_1), _cell(f.separation),
               _cell(f.ar1), _cell(f.ar1_percent), *within,
               _cell(f.ms_per_scan, 1), f.note.replace("|", "/"))
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"Wall time: {results.wall_s:.0f} s."]
    return "\n".join(lines) + "\n"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "data"


def write_report(results: EvalResults, out_dir: str | Path) -> list[Path]:
    """Write results.md, results.json and the plots into out_dir; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "results.md", out / "results.json"]
    atomic_write_text(written[0], markdown(results))
    atomic_write_text(written[1], json.dumps(results.to_json(), indent=1, default=str) + "\n")
    for dataset in results.datasets:
        figs = [f for f in results.figures if f.dataset == dataset.label]
        if any(f.pr_curves for f in figs):
            written.append(_plot_pr(figs, out / f"pr_{_slug(dataset.label)}.png", dataset.label))
        if any(f.recall_at_n for f in figs):
            written.append(_plot_recall(figs, out / f"recall_at_n_{_slug(dataset.label)}.png", dataset.label))
    return written


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_pr(figs: list[Figures], path: Path, title: str) -> Path:
    """PR curves of every method on the dataset's first sequence with revisits (the others are in results.json)."""
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    sequence = next(name for f in figs for name in f.pr_curves)
    for f in figs:
        curve = f.pr_curves.get(sequence)
        if curve:
            ax.plot(curve["recall"], curve["precision"], label=f"{f.method} (F1max {_cell(f.per_sequence[sequence]['f1_max'])})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(f"loop closure: {title}, {'/'.join(Path(sequence.split('#')[0]).parts[-2:])}"[:90], fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_write(path) as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)
    return path


def _plot_recall(figs: list[Figures], path: Path, title: str) -> Path:
    plt = _figure()
    fig, ax = plt.subplots(figsize=(6, 5), dpi=100)
    for f in figs:
        if f.recall_at_n:
            ax.plot(range(1, len(f.recall_at_n) + 1), f.recall_at_n, "o-", markersize=3,
                    label=f"{f.method} (AR@1 {_cell(f.ar1)})")
    ax.set_xlabel("N (top candidates)")
    ax.set_ylabel("average recall @ N")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"retrieval: {title}"[:80], fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_write(path) as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)
    return path
