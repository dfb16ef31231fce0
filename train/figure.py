"""Qualitative forecasts in the style of the paper's Fig. 1, drawn in the AGENT's scene frame.

Per panel: lane centerline segments (grey; intersection lanes lighter), other actors' observed
tracks (faint blue), the AGENT's observed 2 s (yellow), its ground-truth 3 s (red), and the 6
forecast modes (green; line width and opacity by probability, the probability at each endpoint).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patheffects import withStroke

from ssl_lanes.files import atomic_write

from .metrics import scenario_metrics
from .predict import Forecasts

LANE, LANE_INTERSECTION = "#8a8a8a", "#c4c4c4"
OTHERS, HISTORY, TRUTH, MODES = "#5b7fb0", "#f2b600", "#d62728", "#2ca02c"


def history_positions(feats: np.ndarray, ctrs: np.ndarray) -> np.ndarray:
    """Observed positions (A, 20, 2) from displacements feats (A, 20, 3) and step-19 centres
    (A, 2): p_19 = ctrs, p_{t−1} = p_t − d_t; NaN at steps without a sample."""
    disp = feats[:, :, :2].astype(np.float64)
    after = np.cumsum(disp[:, ::-1], axis=1)[:, ::-1]  # Σ_{k ≥ t} d_k
    after = np.concatenate([after[:, 1:], np.zeros_like(after[:, :1])], axis=1)  # Σ_{k > t}
    pos = ctrs[:, None, :].astype(np.float64) - after
    pos[feats[:, :, 2] <= 0] = np.nan
    return pos


def _view(points: np.ndarray, agent: np.ndarray, radius: float) -> tuple[np.ndarray, float]:
    """Centre and half-width of a square around `points` (NaN ignored) with a 10 m margin,
    half-width in [20, `radius`] m, inside ±`radius` of the AGENT."""
    pts = points[np.isfinite(points).all(1)] - agent
    lo, hi = np.minimum(pts.min(0), 0.0), np.maximum(pts.max(0), 0.0)
    half = float(np.clip((hi - lo).max() / 2 + 10.0, 20.0, radius))
    return agent + np.clip((lo + hi) / 2, -radius + half, radius - half), half


def _panel(ax: Axes, scene: dict, modes: np.ndarray, prob: np.ndarray, title: str,
           radius: float) -> None:
    ctr, seg = scene["node_ctrs"].astype(np.float64), scene["node_feats"].astype(np.float64)
    inter = np.asarray(scene["intersect"], bool)
    for mask, colour, z in ((inter, LANE_INTERSECTION, 1), (~inter, LANE, 2)):
        lines = np.stack([ctr[mask] - seg[mask] / 2, ctr[mask] + seg[mask] / 2], axis=1)
        ax.add_collection(LineCollection(lines, colors=colour, linewidths=1.0, zorder=z,
                                         capstyle="round"))

    hist = history_positions(scene["feats"], scene["ctrs"])
    for track in hist[1:]:
        ax.plot(track[:, 0], track[:, 1], color=OTHERS, lw=1.2, alpha=0.45, zorder=3)
    ax.scatter(scene["ctrs"][1:, 0], scene["ctrs"][1:, 1], s=10, color=OTHERS, alpha=0.6,
               zorder=3, linewidths=0)
    ax.plot(hist[0, :, 0], hist[0, :, 1], color=HISTORY, lw=3.0, zorder=6,
            solid_capstyle="round")
    agent = hist[0, -1]
    points = [hist[0], modes.reshape(-1, 2)]

    if "future" in scene:
        fut = np.where(scene["future_valid"][0][:, None], scene["future"][0], np.nan)
        ax.plot(np.r_[agent[0], fut[:, 0]], np.r_[agent[1], fut[:, 1]], color=TRUTH, lw=2.2,
                zorder=7, solid_capstyle="round")
        last = fut[np.isfinite(fut).all(1)]
        if last.size:
            ax.scatter(*last[-1], s=30, color=TRUTH, zorder=8, linewidths=0)
        points.append(fut)

    centre, half = _view(np.concatenate(points), agent, radius)
    rel = prob / prob.max()
    for m in np.argsort(prob, kind="stable"):  # most probable on top
        path = np.vstack([agent, modes[m]])
        ax.plot(path[:, 0], path[:, 1], color=MODES, lw=0.8 + 2.2 * rel[m],
                alpha=0.35 + 0.65 * rel[m], zorder=9 + rel[m], solid_capstyle="round")
        ax.scatter(*modes[m, -1], s=14 + 22 * rel[m], color=MODES, edgecolors="white",
                   linewidths=0.6, zorder=10 + rel[m])
    placed: list[np.ndarray] = []  # label corners; a label overlapping one moves down a line
    width, height = 0.15 * half, 0.06 * half
    for m in np.argsort(-prob, kind="stable"):
        pos = modes[m, -1] + np.array([0.03, 0.01]) * half
        while any(abs(pos[0] - q[0]) < width and abs(pos[1] - q[1]) < height for q in placed):
            pos = pos - np.array([0.0, height])
        placed.append(pos)
        ax.text(*pos, f"{prob[m]:.2f}", fontsize=7, color="#1b5e1b", zorder=11, clip_on=True,
                path_effects=[withStroke(linewidth=2.0, foreground="white")])
    ax.scatter(*agent, s=36, color=HISTORY, edgecolors="black", linewidths=0.6, zorder=12)

    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.tick_params(labelsize=7, length=2)
    ax.set_facecolor("#fbfbfb")


def plot_scenes(scenes: Sequence[dict], forecasts: Forecasts, path: str | Path,
                n: int = 4, radius: float = 60.0) -> Path:
    """Write a PNG of the first `n` scenes with their forecasts; returns `path`.

    `scenes[i]` (scene-frame dicts as `collate` takes: feats, ctrs, node_ctrs, node_feats,
    intersect, optional future / future_valid and seq_id) goes with row i of `forecasts`. Views
    are square, fitted to the AGENT's trajectories, at most ±`radius` m around the AGENT. The
    file has no timestamp metadata: same inputs, same bytes.
    """
    n = min(n, len(scenes), len(forecasts))
    if n < 1:
        raise ValueError("nothing to plot")
    for scene, seq_id in zip(scenes[:n], forecasts.seq_id[:n], strict=True):
        if "seq_id" in scene and int(scene["seq_id"]) != int(seq_id):
            raise ValueError(f"scene {scene['seq_id']} paired with forecast {seq_id}")
    cols = n if n <= 3 else math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4.0 * cols, 4.0 * rows + 0.5), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for i, ax in enumerate(axes):
        if i >= n:
            ax.set_axis_off()
            continue
        scene = scenes[i]
        modes = forecasts.modes[i].astype(np.float64)
        prob = forecasts.probabilities[i].astype(np.float64)
        title = f"seq {int(forecasts.seq_id[i])}"
        if "future" in scene and scene["future_valid"][0].all():
            fde = scenario_metrics(modes[None], prob[None],
                                   scene["future"][:1].astype(np.float64), 6)["minFDE"][0]
            title += f"   minFDE$_6$ = {fde:.2f} m"
        _panel(ax, scene, modes, prob, title, radius)
    handles = [
        Line2D([], [], color=LANE, lw=1.0, label="lane centerline"),
        Line2D([], [], color=LANE_INTERSECTION, lw=1.0, label="intersection lane"),
        Line2D([], [], color=OTHERS, lw=1.2, alpha=0.6, label="other actors (observed)"),
        Line2D([], [], color=HISTORY, lw=3.0, label="AGENT observed 2 s"),
        Line2D([], [], color=TRUTH, lw=2.2, label="ground truth 3 s"),
        Line2D([], [], color=MODES, lw=2.0, marker="o", ms=4,
               label="6 forecasts (probability)"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    fig.suptitle("SSL-Lanes forecasts (scene frame: AGENT heading +x, metres)", fontsize=10)

    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120,
                                                    metadata={"Software": None}))
