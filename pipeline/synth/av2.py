"""Synthetic scenes and city maps → Argoverse 2 motion-forecasting files, as released.

One scenario is two files in `<split>/<scenario_id>/` (docs/format.md#argoverse-2):

- `scenario_<id>.parquet`: one row per (track, timestep), the released columns and types
  (`SCENARIO_SCHEMA`), tracks in `track_id` order, each track's rows in timestep order; 110
  timesteps (50 observed + 60 future; `observed` is `timestep < 50`), or the 50 observed ones on
  the test split (`num_timestamps` 50), as the test split is released.
- `log_map_archive_<id>.json`: the local vector map, `json.dumps(..., sort_keys=True)` of
  `{"drivable_areas": {}, "lane_segments": {...}, "pedestrian_crossings": {}}` — every lane of
  the city whose centerline passes within `LOCAL_MAP_RADIUS` m of the AGENT at step 49, with the
  released lane keys (`centerline`, `id`, `is_intersection`, `lane_type`, left/right boundary, mark
  type and neighbour id, `predecessors`, `successors`). The generator has no drivable areas or
  crossings, so those objects are empty (av2 reads them as such).

Tracks. The focal track is the synthetic AGENT (`object_category` 3, focal). Every track is a
`vehicle` (the generator simulates cars only). The AV (`track_id` "AV") is unscored (1), as in
the released data; any other track observed at every timestep of the file is scored (2) when it
moves (some step at ≥ `HEADING_MIN_SPEED`), unscored when parked, and a track fragment (0)
otherwise. Other `track_id`s are 6-digit numbers, increasing with the step a track first appears.
`velocity_x/y` and `heading` are the noise-free motion's (`traffic.SyntheticScene`): velocity
differs from the positions' central differences by the 0.01 m measurement noise only.

Lanes. A lane's boundaries are its centerline offset by half its width to either side (the
width: the perpendicular distance to a neighbour's centerline, clipped to 3-4.5 m; 3.6 m without
one), thinned to the points that matter (Douglas-Peucker, 1 cm: a straight boundary keeps its
two ends, as released ones do) and rounded to the released 1 cm (z is 0). av2's centerline, the
boundary midline, is then the lane's centerline within 2 cm on road lanes; on curved
intersection connectors av2 pairs the boundary points by arc-length fraction, which drifts where
the curvature varies (up to about 0.3 m on the tightest turns). The `centerline` key holds the
generator's own centerline. Mark types: none on intersection lanes; else DASHED_WHITE towards a
neighbour, SOLID_YELLOW on a left edge and SOLID_WHITE on a right edge without one. Lane type is
VEHICLE. Links and neighbours are the city's, so some point outside the local map, as released.
"""

from __future__ import annotations

import io
import json
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..argoverse2.dataset import map_file, scenario_file
from ..argoverse2.map_json import midpoint_lines
from ..argoverse2.scenario import AV_TRACK, OBS_STEPS, TOTAL_STEPS, scenario_seq_id
from ..arrays import concat_ranges, exclusive_cumsum
from ..constants import AV_TRACK_ID, SAMPLING_HZ
from ..types import Av2City, City, CityMap, TrackCategory
from .traffic import HEADING_MIN_SPEED, SyntheticScene

#: m around the AGENT at step 49 that a scenario's local map covers (the released local maps
#: reach about 130 m; this also covers the whole ±100 m scene box).
LOCAL_MAP_RADIUS = 150.0
#: Timesteps of each split's scenario files.
SPLIT_STEPS = {"train": TOTAL_STEPS, "val": TOTAL_STEPS, "test": OBS_STEPS}
CITY_NAMES = {City.MIA: Av2City.MIAMI, City.PIT: Av2City.PITTSBURGH}
MAP_IDS = {City.MIA: 10316, City.PIT: 10314}  # the v1 map ids of the same cities

SCENARIO_SCHEMA = pa.schema([
    ("observed", pa.bool_()), ("track_id", pa.string()), ("object_type", pa.string()),
    ("object_category", pa.int64()), ("timestep", pa.int64()), ("position_x", pa.float64()),
    ("position_y", pa.float64()), ("heading", pa.float64()), ("velocity_x", pa.float64()),
    ("velocity_y", pa.float64()), ("scenario_id", pa.string()), ("start_timestamp", pa.float64()),
    ("end_timestamp", pa.float64()), ("num_timestamps", pa.int64()),
    ("focal_track_id", pa.string()), ("city", pa.string()), ("map_id", pa.uint64()),
    ("slice_id", pa.string()),
])
_DEFAULT_WIDTH = 3.6
_BOUNDARY_TOLERANCE = 0.01  # m; boundary points closer than this to the simplified line go
_WIDTH_RANGE = (3.0, 4.5)
_NS = 10 ** 9 // SAMPLING_HZ  # nanoseconds per step


def _points(xy: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in np.round(xy, 2)]


def _simplify(xy: np.ndarray, tol: float = _BOUNDARY_TOLERANCE) -> np.ndarray:
    """Douglas-Peucker: the fewest points (ends kept) leaving every dropped one within `tol` m of
    the polyline; rounded to the released 1 cm, without consecutive duplicates."""
    keep = np.zeros(len(xy), dtype=bool)
    keep[[0, -1]] = True
    stack = [(0, len(xy) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        a, b = xy[i], xy[j]
        ab = b - a
        rel = xy[i + 1:j] - a
        length = float(np.hypot(*ab))
        dist = (np.abs(ab[0] * rel[:, 1] - ab[1] * rel[:, 0]) / length if length > 1e-9
                else np.linalg.norm(rel, axis=1))
        k = int(np.argmax(dist))
        if dist[k] > tol:
            keep[i + 1 + k] = True
            stack += [(i, i + 1 + k), (i + 1 + k, j)]
    out = np.round(xy[keep], 2)
    distinct = np.ones(len(out), dtype=bool)
    distinct[1:] = np.any(out[1:] != out[:-1], axis=1)
    return out[distinct] if distinct.sum() >= 2 else out[[0, -1]]


def _point_polyline_distance(p: np.ndarray, poly: np.ndarray) -> float:
    a, ab = poly[:-1], np.diff(poly, axis=0)
    t = np.clip(((p - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t[:, None] * ab), axis=1).min())


class LocalMaps:
    """One city's lanes rendered once as Argoverse 2 JSON; `render` cuts a scenario's local map."""

    def __init__(self, city_map: CityMap) -> None:
        m = self.map = city_map
        self.fragments: list[str] = []
        lefts, rights = [], []
        for r, seg in enumerate(m.segments):
            c = np.asarray(seg.centerline, dtype=np.float64)
            widths = [_point_polyline_distance(c[len(c) // 2], m.centerline(int(nb)))
                      for nb in (m.left[r], m.right[r]) if nb >= 0]
            width = float(np.clip(min(widths), *_WIDTH_RANGE)) if widths else _DEFAULT_WIDTH
            tangent = np.gradient(c, axis=0)
            tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
            normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)  # to the left
            left = _simplify(c + 0.5 * width * normal)
            right = _simplify(c - 0.5 * width * normal)
            lefts.append(np.column_stack([left, np.zeros(len(left))]))
            rights.append(np.column_stack([right, np.zeros(len(right))]))
            if seg.is_intersection:
                marks = ("NONE", "NONE")
            else:
                marks = ("DASHED_WHITE" if seg.l_neighbor_id is not None else "SOLID_YELLOW",
                         "DASHED_WHITE" if seg.r_neighbor_id is not None else "SOLID_WHITE")
            lane = {
                "centerline": _points(c), "id": int(seg.id),
                "is_intersection": bool(seg.is_intersection), "lane_type": "VEHICLE",
                "left_lane_boundary": _points(left), "left_lane_mark_type": marks[0],
                "left_neighbor_id": seg.l_neighbor_id,
                "predecessors": [int(i) for i in seg.predecessors],
                "right_lane_boundary": _points(right), "right_lane_mark_type": marks[1],
                "right_neighbor_id": seg.r_neighbor_id,
                "successors": [int(i) for i in seg.successors],
            }
            self.fragments.append(f"{json.dumps(str(seg.id))}: {json.dumps(lane, sort_keys=True)}")
        self.key_order = np.argsort(np.array([str(i) for i in m.lane_ids]), kind="stable")
        self.rank = np.empty(m.num_lanes, dtype=np.int64)
        self.rank[self.key_order] = np.arange(m.num_lanes)
        #: av2's centerline of every lane (the midline of the rounded boundaries): what a reader
        #: of the files sees, for the density figures.
        self.midlines = midpoint_lines(lefts, rights) if m.num_lanes else []

    def rows_near(self, centre: np.ndarray, radius: float = LOCAL_MAP_RADIUS) -> np.ndarray:
        """Rows (ascending) whose centerline passes within `radius` m of `centre`."""
        m = self.map
        rows = m.rows_near(float(centre[0]), float(centre[1]), radius)
        if rows.size == 0:
            return rows
        off = m.centerline_offsets
        segs = np.maximum(off[rows + 1] - off[rows] - 1, 1)  # a one-point lane: a null segment
        start = concat_ranges(off[rows], segs)
        a = m.centerline_points[start]
        ab = m.centerline_points[np.minimum(start + 1, np.repeat(off[rows + 1] - 1, segs))] - a
        t = np.clip(((centre - a) * ab).sum(axis=1) / np.maximum((ab * ab).sum(axis=1), 1e-12),
                    0.0, 1.0)
        dist = np.linalg.norm(centre - (a + t[:, None] * ab), axis=1)
        return rows[np.minimum.reduceat(dist, exclusive_cumsum(segs)) <= radius]

    def render(self, rows: np.ndarray) -> str:
        """The log map JSON of lanes `rows`: equal to json.dumps(doc, sort_keys=True)."""
        ordered = rows[np.argsort(self.rank[rows], kind="stable")]
        lanes = ", ".join(self.fragments[r] for r in ordered.tolist())
        return (f'{{"drivable_areas": {{}}, "lane_segments": {{{lanes}}}, '
                f'"pedestrian_crossings": {{}}}}')

    def lane_nodes_within(self, rows: np.ndarray, centre: np.ndarray, half: float = 100.0) -> int:
        """Segment nodes (midpoints) of the av2 centerlines of `rows` within ±half m of centre."""
        if rows.size == 0:
            return 0
        pts = np.stack([self.midlines[r] for r in rows.tolist()])  # (n, 10, 2)
        mids = (pts[:, 1:] + pts[:, :-1]) / 2
        return int(np.all(np.abs(mids - centre) <= half, axis=-1).sum())


@dataclass(frozen=True)
class WrittenScenario:
    scenario_id: str
    seq_id: int  # scenario_seq_id(scenario_id), the shards' key
    city: str
    lanes: int  # lanes in the local map
    lane_nodes_100m: int
    actors_now_100m: int
    rows: int


def _track_columns(scene: SyntheticScene, rng: np.random.Generator
                   ) -> tuple[list[str], np.ndarray]:
    """AV2 track ids (per track of the scene) and categories (module docstring)."""
    seq = scene.sequence
    k, t = seq.num_tracks, seq.num_steps
    first = np.full(k, t, dtype=np.int64)
    np.minimum.at(first, seq.row_track, seq.row_step.astype(np.int64))
    counts = np.bincount(seq.row_track, minlength=k)
    speed = np.linalg.norm(scene.velocity, axis=1)
    moving = np.zeros(k, dtype=bool)
    np.logical_or.at(moving, seq.row_track, speed >= HEADING_MIN_SPEED)
    is_av = np.array([tid == AV_TRACK_ID for tid in seq.track_ids])
    category = np.where(counts == t, np.where(moving, TrackCategory.SCORED_TRACK,
                                              TrackCategory.UNSCORED_TRACK),
                        TrackCategory.TRACK_FRAGMENT).astype(np.int64)
    category[is_av] = TrackCategory.UNSCORED_TRACK
    category[0] = TrackCategory.FOCAL_TRACK
    base = int(rng.integers(100_000, 800_000))
    others = np.flatnonzero(~is_av)
    order = others[np.lexsort((others, first[others]))]
    ids = [AV_TRACK] * k
    for rank, track in enumerate(order.tolist()):
        ids[track] = str(base + 10 * rank + int(rng.integers(0, 10)))
    return ids, category


def write_scenario(folder: Path, scene: SyntheticScene, local: LocalMaps,
                   rng: np.random.Generator) -> WrittenScenario:
    """Write one scene as `folder/<scenario_id>/` (module docstring); draws its ids from `rng`."""
    seq = scene.sequence
    num_ts = seq.num_steps
    sid = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    slice_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
    names, category = _track_columns(scene, rng)
    name = np.array(names)
    order = np.lexsort((seq.row_step, name[seq.row_track]))
    track, step = seq.row_track[order], seq.row_step[order].astype(np.int64)
    n = len(order)
    start_ns = float(int(round(float(seq.timestamps[0]) * 1e6)) * 1000)
    city = CITY_NAMES[City(seq.city)].value
    columns = {
        "observed": step < OBS_STEPS,
        "track_id": name[track], "object_type": np.full(n, "vehicle"),
        "object_category": category[track], "timestep": step,
        "position_x": seq.xy[order, 0], "position_y": seq.xy[order, 1],
        "heading": np.round(scene.heading[order], 6),
        "velocity_x": np.round(scene.velocity[order, 0], 4),
        "velocity_y": np.round(scene.velocity[order, 1], 4),
        "scenario_id": np.full(n, sid), "start_timestamp": np.full(n, start_ns),
        "end_timestamp": np.full(n, start_ns + (num_ts - 1) * _NS),
        "num_timestamps": np.full(n, num_ts, dtype=np.int64),
        "focal_track_id": np.full(n, names[0]),
        "city": np.full(n, city), "map_id": np.full(n, MAP_IDS[City(seq.city)], dtype=np.uint64),
        "slice_id": np.full(n, slice_id),
    }
    table = pa.Table.from_arrays([pa.array(columns[f.name], type=f.type) for f in SCENARIO_SCHEMA],
                                 schema=SCENARIO_SCHEMA)
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="snappy")

    now = seq.row_step == OBS_STEPS - 1
    centre = seq.xy[(seq.row_track == 0) & now][0]
    rows = local.rows_near(centre)
    out = folder / sid
    out.mkdir()
    (out / scenario_file(sid)).write_bytes(buf.getvalue())
    (out / map_file(sid)).write_text(local.render(rows), encoding="utf-8")
    actors = int(np.all(np.abs(seq.xy[now] - centre) <= 100.0, axis=1).sum())
    return WrittenScenario(sid, scenario_seq_id(sid), city, int(rows.size),
                           local.lane_nodes_within(rows, centre), actors, n)
