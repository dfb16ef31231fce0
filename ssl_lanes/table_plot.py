"""A table's paired differences as a forest plot (`ssl-lanes table show NAME --format png`).

One panel per metric, one line per row that has a reference row: the mean of row − reference
over seeds (dot), its 95 % t interval paired by seed (bar), and each seed's own difference (small
marks). A bar that crosses the dashed zero line is a difference the seeds cannot tell from noise.
Rows are compared with their reference on the same seeds only, exactly as the Markdown table.
"""

from __future__ import annotations

import io

from matplotlib.figure import Figure

from .tables import TableResult

ROW, SEED, ZERO = "#1f4e8c", "#7f7f7f", "#444444"
BETTER_LOWER = "lower is better"


def forest_figure(res: TableResult) -> Figure:
    """Panels in `res.spec.metrics` order; in each, per compared row (top to bottom in table
    order) a line of per-seed ticks, then the interval bar (if n > 1) and the mean dot."""
    spec = res.spec
    compared = [rr for rr in res.rows if rr.reference is not None]
    if not compared:
        raise ValueError(f"table {spec.name} has no row with a reference row to compare with")
    metrics = spec.metrics
    cols = min(3, len(metrics))
    rows_n = -(-len(metrics) // cols)
    height = 0.9 + 0.32 * len(compared)
    fig = Figure(figsize=(4.2 * cols + 2.8, height * rows_n + 0.9), layout="constrained")
    axes = fig.subplots(rows_n, cols, squeeze=False, sharey=True)
    labels = [f"{rr.row.name} − {rr.reference}" for rr in compared]
    ys = list(range(len(compared)))[::-1]
    for i, metric in enumerate(metrics):
        ax = axes[i // cols][i % cols]
        unit = " (pct. points)" if metric in spec.percent else " (m)"
        for y, rr in zip(ys, compared, strict=True):
            cell = rr.cells[metric]
            ref = next(r for r in res.rows if r.row.name == rr.reference).cells[metric]
            diffs = [v - ref.values[s] for s, v in cell.values.items() if s in ref.values]
            ax.plot(diffs, [y] * len(diffs), "|", color=SEED, markersize=7, zorder=2)
            d = cell.delta
            if d is None:
                continue
            if d.lo is not None and d.hi is not None:
                ax.plot([d.lo, d.hi], [y, y], "-", color=ROW, linewidth=2.2, zorder=3)
            ax.plot([d.mean], [y], "o", color=ROW, markersize=5, zorder=4)
        ax.axvline(0.0, color=ZERO, linestyle="--", linewidth=0.8, zorder=1)
        ax.set_title(f"Δ {metric}{unit}, {BETTER_LOWER}", fontsize=9)
        ax.set_yticks(ys, labels, fontsize=8)
        ax.tick_params(axis="x", labelsize=8)
        ax.grid(axis="x", color="#e5e5e5", linewidth=0.6)
        ax.set_ylim(-0.7, len(compared) - 0.3)
    for j in range(len(metrics), rows_n * cols):
        axes[j // cols][j % cols].set_visible(False)
    h = res.header
    fig.suptitle(f"{spec.title}: row − reference, mean and 95 % interval paired over "
                 f"{len(res.seeds)} seeds (ticks: single seeds)\n{h['dataset']}; steps "
                 f"{h['steps']}, batch {h['batch']}; revision {h['revision']}", fontsize=9)
    return fig


def render_png(res: TableResult, dpi: int = 120) -> bytes:
    """The forest plot as PNG bytes (deterministic: no timestamp or version in the file)."""
    buf = io.BytesIO()
    forest_figure(res).savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()
