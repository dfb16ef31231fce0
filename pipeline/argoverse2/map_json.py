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

from ..constants import MAX_ABS_COORD
from ..types import Av2City, CityMap, LaneSegment, TurnDirection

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
    points = np.asarray(points, dtype=np.float64)
    step = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if (step == 0).any():
        points = points[np.r_[True, step > 0]]
        step = step[step > 0]
    n = points.shape[0]
    eq = np.linspace(0, 1, t)
    chord = step / step.sum()
    cumarc = np.zeros(n)
    cumarc[1:] = np.cumsum(chord)
    bins = np.digitize(eq, bins=cumarc).astype(int)
    bins[(bins <= 0) | (eq <= 0)] = 1
    bins[(bins >= n) | (eq >= 1)] = n - 1
    s = (eq - cumarc[bins - 1]) / chord[bins - 1]
    return points[bins - 1] + (points[bins] - points[bins - 1]) * s[:, None]


def midpoint_line(left: np.ndarray, right: np.ndarray, num: int = CENTERLINE_POINTS
                  ) -> np.ndarray:
    """(n, 2) centerline of a lane from its (M, 3) left and (N, 3) right boundaries (av2's
    `compute_midpoint_line`)."""
    if len(left) == 1 or len(right) == 1:
        single, arc = (left, right) if len(left) == 1 else (right, left)
        return ((single + arc) / 2.0)[:, :2]
    return ((interp_arc(num, left) + interp_arc(num, right)) / 2.0)[:, :2]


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
    if not np.isfinite(xyz).all() or (np.abs(xyz[:, :2]) > MAX_ABS_COORD).any():
        raise ValueError(f"{where}: {key} has a non-finite or implausible coordinate "
                         f"(|x|, |y| <= {MAX_ABS_COORD:.0f} m)")
    if len(xyz) > 1 and not (np.linalg.norm(np.diff(xyz, axis=0), axis=1) > 0).any():
        xyz = xyz[:1]  # all points equal: a one-point boundary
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


def _segment(key: str, lane: Any) -> LaneSegment:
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
    centerline = midpoint_line(_boundary(lane, "left_lane_boundary", where),
                               _boundary(lane, "right_lane_boundary", where))
    return LaneSegment(
        id=lane_id, centerline=centerline, has_traffic_control=False,
        turn_direction=turn_from_geometry(centerline, lane["is_intersection"]),
        is_intersection=lane["is_intersection"],
        l_neighbor_id=_optional_id(lane["left_neighbor_id"], where, "left_neighbor_id"),
        r_neighbor_id=_optional_id(lane["right_neighbor_id"], where, "right_neighbor_id"),
        predecessors=_ids(lane["predecessors"], where, "predecessors"),
        successors=_ids(lane["successors"], where, "successors"),
    )


def parse_log_map(data: bytes, source: str, city: Av2City) -> CityMap:
    """The lane graph of one log map JSON (raises `DataError` naming `source`)."""
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(source, f"not valid JSON (truncated or corrupt?): {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("lane_segments"), dict):
        raise DataError(source, "no lane_segments object (not an Argoverse 2 log map)")
    try:
        segments = [_segment(k, v) for k, v in doc["lane_segments"].items()]
    except ValueError as e:
        raise DataError(source, str(e)) from None
    segments.sort(key=lambda s: s.id)
    for a, b in zip(segments, segments[1:], strict=False):
        if a.id == b.id:
            raise DataError(source, f"lane segment id {a.id} appears twice")
    return CityMap.from_segments(city, mirror_topology(segments), source=source)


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
