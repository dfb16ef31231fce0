"""Vectorised curve helpers for the synthetic road generator (all angles in radians)."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def unit(angle: np.ndarray | float) -> np.ndarray:
    """Unit vectors (..., 2) pointing at `angle`."""
    a = np.asarray(angle, dtype=np.float64)
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def heading(v: np.ndarray) -> np.ndarray:
    """Angles of vectors (..., 2)."""
    return np.arctan2(v[..., 1], v[..., 0])


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (n,) of a polyline (n, 2), starting at 0."""
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(d)])


def hermite_polyline(
    knots: np.ndarray, tangents: np.ndarray, step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sample a C1 cubic Hermite spline through `knots` (k, 2) with unit `tangents` (k, 2).

    Each piece uses tangent magnitudes equal to its chord length. Returns points (n, 2), about
    `step` metres apart, and their unit tangents (n, 2); the first and last points are the end
    knots.
    """
    p0, p1 = knots[:-1], knots[1:]
    chord = np.linalg.norm(p1 - p0, axis=1)
    m0 = tangents[:-1] * chord[:, None]
    m1 = tangents[1:] * chord[:, None]
    counts = np.maximum(2, np.ceil(chord / step).astype(np.int64))
    piece = np.repeat(np.arange(len(chord)), counts)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    t = (np.arange(piece.size) - start[piece]) / counts[piece]
    piece = np.append(piece, len(chord) - 1)
    t = np.append(t, 1.0)[:, None]
    t2, t3 = t * t, t * t * t
    pts = ((2 * t3 - 3 * t2 + 1) * p0[piece] + (t3 - 2 * t2 + t) * m0[piece]
           + (-2 * t3 + 3 * t2) * p1[piece] + (t3 - t2) * m1[piece])
    der = ((6 * t2 - 6 * t) * p0[piece] + (3 * t2 - 4 * t + 1) * m0[piece]
           + (-6 * t2 + 6 * t) * p1[piece] + (3 * t2 - 2 * t) * m1[piece])
    pts[0], pts[-1] = knots[0], knots[-1]
    return pts, der / np.linalg.norm(der, axis=1, keepdims=True)


def min_radius(points: np.ndarray) -> float:
    """Smallest turning radius of a polyline (heading change per unit length); inf if straight."""
    d = np.diff(points, axis=0)
    if len(d) < 2:
        return float("inf")
    turn = np.abs(wrap_angle(np.diff(heading(d))))
    length = 0.5 * (np.linalg.norm(d[1:], axis=1) + np.linalg.norm(d[:-1], axis=1))
    curvature = turn / np.maximum(length, 1e-9)
    return float(1.0 / curvature.max()) if curvature.max() > 0 else float("inf")


def bezier_connectors(
    p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray,
    n_points: int = 10, n_dense: int = 41,
) -> np.ndarray:
    """Cubic Bézier curves from p0 (heading unit h0) to p3 (arriving with unit heading h3).

    Control arms follow the circular-arc rule (2/3)/(1 + cos(dθ/2)) × chord, so a 90° turn is close
    to a quarter circle. Each curve is resampled to `n_points` points equally spaced in arc length;
    the end points are exactly p0 and p3. Inputs (M, 2); returns (M, n_points, 2).
    """
    dtheta = np.abs(wrap_angle(heading(h3) - heading(h0)))
    arm = (2.0 / 3.0) / (1.0 + np.cos(dtheta / 2.0)) * np.linalg.norm(p3 - p0, axis=1)
    c1 = p0 + h0 * arm[:, None]
    c2 = p3 - h3 * arm[:, None]
    t = np.linspace(0.0, 1.0, n_dense)[None, :, None]
    u = 1.0 - t
    dense = (u ** 3 * p0[:, None] + 3 * u * u * t * c1[:, None]
             + 3 * u * t * t * c2[:, None] + t ** 3 * p3[:, None])
    seg = np.linalg.norm(np.diff(dense, axis=1), axis=2)
    cum = np.concatenate([np.zeros((len(p0), 1)), np.cumsum(seg, axis=1)], axis=1)
    target = cum[:, -1:] * np.linspace(0.0, 1.0, n_points)[None, :]
    idx = np.clip((cum[:, None, :] <= target[:, :, None]).sum(axis=2) - 1, 0, n_dense - 2)
    rows = np.arange(len(p0))[:, None]
    lo, hi = cum[rows, idx], cum[rows, idx + 1]
    frac = ((target - lo) / np.maximum(hi - lo, 1e-12))[..., None]
    out = dense[rows, idx] * (1.0 - frac) + dense[rows, idx + 1] * frac
    out[:, 0], out[:, -1] = p0, p3
    return out
