"""Argoverse 2 local vector maps (`log_map_archive_<id>.json`) → `CityMap`.

See docs/format.md#argoverse-2.

Only the lane segments are read (drivable areas and pedestrian crossings are not used). Each lane's
centerline is the midline of its left and right boundaries exactly as av2 computes it
(`ArgoverseStaticMap.get_lane_segment_centerline`): both boundaries resampled to
`CENTERLINE_POINTS` points equally spaced in 3-D chord length, then averaged (a one-point
boundary pivots: the other boundary's points averaged with it). Only x, y are kept. AV2 maps have no
turn direction and no traffic control: `has_traffic_control` is False, and `turn_direction` is
derived from geometry — an intersection lane whose centerline heading turns by at least
`TURN_ANGLE_DEG` (first to last segment, counter-clockwise positive) is LEFT, by at most
−`TURN_ANGLE_DEG` RIGHT, anything else NONE. Lanes are stored in ascending lane-id order.

Released maps do not always list a link from both ends (the sensor-dataset logs list many
successors whose predecessor list is empty), so the topology is mirrored: lane j is lane i's
predecessor whenever either lane says so (j lists i as successor, or i lists j as predecessor),
and the same for successors. Links a lane lists come first, as written, then the mirrored ones
in ascending id. References to lanes outside the local map are kept as written (the lane graph
drops them).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import replace
from typing import Any

import numpy as np

from ssl_lanes.errors import DataError

from ..arrays import concat_ranges, exclusive_cumsum
from ..constants import HALLUC_HALF_WIDTH, MAX_ABS_COORD
from ..types import Av2City, CityMap, LaneSegment, TurnDirection, halluc_bbox

#: Points of an av2 centerline (`av2.geometry.interpolate.NUM_CENTERLINE_INTERP_PTS`): 9 segment
#: nodes per lane, as a typical Argoverse v1 lane.
CENTERLINE_POINTS = 10
#: Heading change (degrees) from which an intersection lane counts as a left / right turn.
TURN_ANGLE_DEG = 45.0
_LANE_KEYS = ("id", "is_intersection", "left_lane_boundary", "right_lane_boundary",
              "predecessors", "successors", "left_neighbor_id", "right_neighbor_id")


def interp_arc(t: int, points: np.ndarray) -> np.ndarray:
    """`t` points equally spaced in chord length along a polyline (n ≥ 2 distinct points), the
    algorithm of av2's `interp_arc`; consecutive duplicate points are dropped first (av2 divides
    by their zero length)."""
    flat, n = _dedupe(np.asarray(points, dtype=np.float64), np.array([len(points)]))
    return interp_arcs(t, flat, n)[0]


def _dedupe(flat: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated polylines (lengths `n`) without consecutive duplicate points."""
    keep = np.ones(len(flat), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(flat, axis=0), axis=1) > 0
    keep[exclusive_cumsum(n)] = True  # every polyline keeps its first point
    owner = np.repeat(np.arange(n.size), n)
    return flat[keep], np.bincount(owner[keep], minlength=n.size)


def interp_arcs(t: int, flat: np.ndarray, n: np.ndarray) -> np.ndarray:
    """`interp_arc` of many polylines at once: concatenated points `flat` (P, d), lengths `n`
    (each ≥ 2, no consecutive duplicates) → (len(n), t, d). Each row is computed with the same
    floating-point operations as the one-polyline algorithm (padded rows; per-length sums)."""
    rows, width = n.size, int(n.max())
    mask = np.arange(width) < n[:, None]
    pts = np.zeros((rows, width, flat.shape[1]))
    pts[mask] = flat
    step = np.linalg.norm(np.diff(pts, axis=1), axis=2)
    step[~mask[:, 1:]] = 0.0
    total = np.empty(rows)
    for m in np.unique(n):  # np.sum over exactly each row's steps (pairwise order depends on m)
        sel = n == m
        total[sel] = step[sel, :m - 1].sum(axis=1)
    chord = step / total[:, None]
    cumarc = np.zeros((rows, width))
    cumarc[:, 1:] = np.cumsum(chord, axis=1)
    eq = np.linspace(0, 1, t)
    bins = (np.where(mask, cumarc, np.inf)[:, None, :] <= eq[None, :, None]).sum(-1)
    bins[(bins <= 0) | (eq <= 0)] = 1
    nn = np.broadcast_to(n[:, None], bins.shape)
    bins = np.where((bins >= nn) | (eq >= 1), nn - 1, bins)
    r = np.arange(rows)[:, None]
    s = (eq - cumarc[r, bins - 1]) / chord[r, bins - 1]
    return pts[r, bins - 1] + (pts[r, bins] - pts[r, bins - 1]) * s[..., None]


def midpoint_line(left: np.ndarray, right: np.ndarray, num: int = CENTERLINE_POINTS
                  ) -> np.ndarray:
    """(n, 2) centerline of a lane from its (M, 3) left and (N, 3) right boundaries (av2's
    `compute_midpoint_line`)."""
    return midpoint_lines([left], [right], num)[0]


def midpoint_lines(lefts: list[np.ndarray], rights: list[np.ndarray],
                   num: int = CENTERLINE_POINTS) -> list[np.ndarray]:
    """`midpoint_line` of many lanes at once (one `interp_arcs` call for all boundaries). A
    boundary whose points are all equal counts as a one-point boundary."""
    count = len(lefts)
    bounds = [*lefts, *rights]
    n0 = np.array([len(b) for b in bounds])
    flat, n = _dedupe(np.concatenate(bounds), n0)
    out: list[np.ndarray | None] = [None] * count
    single = (n[:count] == 1) | (n[count:] == 1)
    for i in np.flatnonzero(single):  # av2's compute_mid_pivot_arc
        one, arc = (lefts[i], rights[i]) if n[i] == 1 else (rights[i], lefts[i])
        out[i] = ((one[:1] + arc) / 2.0)[:, :2]
    pairs = np.flatnonzero(~single)
    if pairs.size:
        rows = np.concatenate([pairs, pairs + count])
        arcs = interp_arcs(num, flat[concat_ranges(exclusive_cumsum(n)[rows], n[rows])],
                           n[rows])
        mid = (arcs[:pairs.size] + arcs[pairs.size:]) / 2.0
        for k, i in enumerate(pairs.tolist()):
            out[i] = mid[k, :, :2]
    return out  # type: ignore[return-value]


def turn_from_geometry(centerline: np.ndarray, is_intersection: bool,
                       angle_deg: float = TURN_ANGLE_DEG) -> TurnDirection:
    """LEFT / RIGHT for an intersection lane turning by ≥ `angle_deg`, else NONE (module doc)."""
    if not is_intersection or len(centerline) < 3:
        return TurnDirection.NONE
    d0, d1 = centerline[1] - centerline[0], centerline[-1] - centerline[-2]
    turn = math.atan2(d0[0] * d1[1] - d0[1] * d1[0], d0[0] * d1[0] + d0[1] * d1[1])
    limit = math.radians(angle_deg)
    if turn >= limit:
        return TurnDirection.LEFT
    if turn <= -limit:
        return TurnDirection.RIGHT
    return TurnDirection.NONE


def _boundary(lane: dict, key: str, where: str) -> np.ndarray:
    pts = lane[key]
    if not isinstance(pts, list) or not pts:
        raise ValueError(f"{where}: {key} must be a non-empty list of points")
    try:
        xyz = np.array([[float(p["x"]), float(p["y"]), float(p.get("z", 0.0))] for p in pts])
    except (TypeError, KeyError, ValueError) as e:
        raise ValueError(f"{where}: {key} has a point without numeric x, y ({e!r})") from None
    if not (np.abs(xyz[:, :2]) <= MAX_ABS_COORD).all() or not np.isfinite(xyz[:, 2]).all():
        raise ValueError(f"{where}: {key} has a non-finite or implausible coordinate "
                         f"(|x|, |y| <= {MAX_ABS_COORD:.0f} m)")
    return xyz


def _ids(value: Any, where: str, key: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(i, int) and not isinstance(i, bool)
                                              for i in value):
        raise ValueError(f"{where}: {key} must be a list of integer lane ids")
    return tuple(value)


def _optional_id(value: Any, where: str, key: str) -> int | None:
    if value is None or (isinstance(value, int) and not isinstance(value, bool)):
        return value
    raise ValueError(f"{where}: {key} must be an integer lane id or null")


def _checked(key: str, lane: Any) -> tuple[dict, np.ndarray, np.ndarray]:
    """The lane's JSON object and its (M, 3) left and (N, 3) right boundaries, checked."""
    where = f"lane segment {key}"
    if not isinstance(lane, dict):
        raise ValueError(f"{where}: not a JSON object")
    missing = [k for k in _LANE_KEYS if k not in lane]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}")
    lane_id = lane["id"]
    if not isinstance(lane_id, int) or isinstance(lane_id, bool):
        raise ValueError(f"{where}: id {lane_id!r} is not an integer")
    if not isinstance(lane["is_intersection"], bool):
        raise ValueError(f"{where}: is_intersection must be true or false")
    for k in ("left_neighbor_id", "right_neighbor_id"):
        _optional_id(lane[k], where, k)
    for k in ("predecessors", "successors"):
        _ids(lane[k], where, k)
    return (lane, _boundary(lane, "left_lane_boundary", where),
            _boundary(lane, "right_lane_boundary", where))


def _segment(lane: dict, centerline: np.ndarray) -> LaneSegment:
    return LaneSegment(
        id=lane["id"], centerline=centerline, has_traffic_control=False,
        turn_direction=turn_from_geometry(centerline, lane["is_intersection"]),
        is_intersection=lane["is_intersection"],
        l_neighbor_id=lane["left_neighbor_id"], r_neighbor_id=lane["right_neighbor_id"],
        predecessors=tuple(lane["predecessors"]), successors=tuple(lane["successors"]),
    )


def _bboxes(centerlines: list[np.ndarray]) -> np.ndarray:
    """`halluc_bbox` of every centerline; the 10-point ones in one vectorised pass (the same
    operations per lane)."""
    out = np.empty((len(centerlines), 4))
    n = np.array([len(c) for c in centerlines])
    full = np.flatnonzero(n == CENTERLINE_POINTS)
    if full.size:
        c = np.stack([centerlines[i] for i in full])
        tangent = np.gradient(c, axis=1)
        norm = np.linalg.norm(tangent, axis=2, keepdims=True)
        normal = np.stack([-tangent[..., 1], tangent[..., 0]], axis=2) / np.maximum(norm, 1e-12)
        poly = np.concatenate([c + HALLUC_HALF_WIDTH * normal, c - HALLUC_HALF_WIDTH * normal],
                              axis=1)
        out[full] = np.concatenate([poly.min(axis=1), poly.max(axis=1)], axis=1)
    for i in np.flatnonzero(n != CENTERLINE_POINTS):
        out[i] = halluc_bbox(centerlines[i])
    return out


def parse_log_map(data: bytes, source: str, city: Av2City) -> CityMap:
    """The lane graph of one log map JSON (raises `DataError` naming `source`)."""
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise DataError(source, f"not valid JSON (truncated or corrupt?): {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("lane_segments"), dict):
        raise DataError(source, "no lane_segments object (not an Argoverse 2 log map)")
    try:
        lanes = sorted((_checked(k, v) for k, v in doc["lane_segments"].items()),
                       key=lambda t: t[0]["id"])
    except ValueError as e:
        raise DataError(source, str(e)) from None
    for a, b in zip(lanes, lanes[1:], strict=False):
        if a[0]["id"] == b[0]["id"]:
            raise DataError(source, f"lane segment id {a[0]['id']} appears twice")
    if not lanes:
        return CityMap.from_segments(city, [], source=source)
    centerlines = midpoint_lines([t[1] for t in lanes], [t[2] for t in lanes])
    segments = mirror_topology([_segment(t[0], c)
                                for t, c in zip(lanes, centerlines, strict=True)])
    return CityMap(city=city, segments=tuple(segments), halluc_bbox=_bboxes(centerlines),
                   source=source)


def mirror_topology(segments: list[LaneSegment]) -> list[LaneSegment]:
    """The segments with every predecessor / successor link listed from both ends."""
    by_id = {s.id: s for s in segments}
    pre: defaultdict[int, set[int]] = defaultdict(set)
    suc: defaultdict[int, set[int]] = defaultdict(set)
    for s in segments:
        for q in s.successors:
            if q in by_id and s.id not in by_id[q].predecessors:
                pre[q].add(s.id)
        for p in s.predecessors:
            if p in by_id and s.id not in by_id[p].successors:
                suc[p].add(s.id)
    return [replace(s, predecessors=s.predecessors + tuple(sorted(pre[s.id])),
                    successors=s.successors + tuple(sorted(suc[s.id])))
            if s.id in pre or s.id in suc else s for s in segments]
