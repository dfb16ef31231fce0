"""Typed records shared by every dataset adapter: cities, tracks, sequences, lane segments, maps.

In the spirit of av2-api: enums for closed vocabularies, frozen dataclasses for records, and
columnar numpy arrays wherever a hot path (preprocessing) reads many values at once.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, IntEnum

import numpy as np

from .constants import CITY_MAP_IDS, HALLUC_HALF_WIDTH


class City(str, Enum):
    """Argoverse v1 cities, named with the released codes."""

    MIA = "MIA"
    PIT = "PIT"

    @property
    def map_id(self) -> int:
        return CITY_MAP_IDS[self.value]


class Av2City(str, Enum):
    """Argoverse 2 motion-forecasting cities, named as the scenario files' `city` column."""

    AUSTIN = "austin"
    DEARBORN = "dearborn"
    MIAMI = "miami"
    PALO_ALTO = "palo-alto"
    PITTSBURGH = "pittsburgh"
    WASHINGTON_DC = "washington-dc"


class ObjectType(IntEnum):
    """OBJECT_TYPE of a forecasting track; the integer codes are what shards store."""

    AGENT = 0
    AV = 1
    OTHERS = 2


class Av2ObjectType(IntEnum):
    """Argoverse 2 `object_type` (10-class taxonomy), in av2's enum order; shards store the codes
    in `object_classes` (docs/format.md#argoverse-2)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    MOTORCYCLIST = 2
    CYCLIST = 3
    BUS = 4
    STATIC = 5
    BACKGROUND = 6
    CONSTRUCTION = 7
    RIDERLESS_BICYCLE = 8
    UNKNOWN = 9


class TrackCategory(IntEnum):
    """Argoverse 2 `object_category` of a track, with av2's codes (stored in `categories`)."""

    TRACK_FRAGMENT = 0
    UNSCORED_TRACK = 1
    SCORED_TRACK = 2
    FOCAL_TRACK = 3


class TurnDirection(IntEnum):
    """`turn_direction` of a lane segment; codes are what arrays store."""

    NONE = 0
    LEFT = 1
    RIGHT = 2


class Maneuver(IntEnum):
    """The six AGENT maneuver classes (docs/labels.md#maneuvers); labels store codes, -1 = none."""

    MAINTAIN_SPEED = 0
    ACCELERATE = 1
    DECELERATE = 2
    TURN_LEFT = 3
    TURN_RIGHT = 4
    LANE_CHANGE = 5


class Split(str, Enum):
    TRAIN = "train"
    VAL = "val"
    TEST = "test"


@dataclass(frozen=True)
class LaneSegment:
    """One `<way>` of a vector map: a lane segment with its centerline and topology."""

    id: int
    centerline: np.ndarray  # (n, 2) float64, city frame, in driving direction
    has_traffic_control: bool
    turn_direction: TurnDirection
    is_intersection: bool
    l_neighbor_id: int | None
    r_neighbor_id: int | None
    predecessors: tuple[int, ...] = ()
    successors: tuple[int, ...] = ()


@dataclass(frozen=True)
class ForecastingSequence:
    """One forecasting CSV, columnar.

    Tracks are numbered AGENT first, then the others sorted by TRACK_ID (docs/format.md#actors).
    Rows are sorted by (track, step). `step` is the rank of the row's timestamp among the file's
    sorted unique timestamps.
    """

    seq_id: int
    city: City | Av2City
    source: str  # file or tar member the sequence came from, for error messages
    timestamps: np.ndarray  # (T,) float64, sorted unique
    track_ids: tuple[str, ...]  # (K,)
    object_types: np.ndarray  # (K,) int8 ObjectType codes; object_types[0] == AGENT
    row_track: np.ndarray  # (R,) int32 track index of each row
    row_step: np.ndarray  # (R,) int16 step of each row
    xy: np.ndarray  # (R, 2) float64 city-frame positions
    #: Dataset-specific extras (empty for Argoverse v1). `track_attrs`: (K,) int8 codes per track,
    #: stored per kept actor as shard columns of the same name; `scene_attrs`: strings stored as
    #: scalar shard columns (AV2: `object_classes`, `categories`; `scenario_id`).
    track_attrs: Mapping[str, np.ndarray] = field(default_factory=dict)
    scene_attrs: Mapping[str, str] = field(default_factory=dict)
    #: The scene's own map, for datasets that ship one per scenario (AV2); None = the city's map.
    city_map: CityMap | None = None

    @property
    def num_steps(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def num_tracks(self) -> int:
        return len(self.track_ids)

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions as a (K, T, 2) array (NaN where missing) and the (K, T) validity mask."""
        k, t = self.num_tracks, self.num_steps
        pos = np.full((k, t, 2), np.nan)
        valid = np.zeros((k, t), dtype=bool)
        pos[self.row_track, self.row_step] = self.xy
        valid[self.row_track, self.row_step] = True
        return pos, valid

    def track_xy(self, track: int) -> tuple[np.ndarray, np.ndarray]:
        """(steps, xy) of one track, in step order."""
        lo, hi = np.searchsorted(self.row_track, [track, track + 1])
        return self.row_step[lo:hi], self.xy[lo:hi]


def halluc_bbox(centerline: np.ndarray, half_width: float = HALLUC_HALF_WIDTH) -> np.ndarray:
    """Axis-aligned bbox [x_min, y_min, x_max, y_max] of the lane polygon = centerline ± half_width.

    The polygon is the centerline offset by `half_width` along the per-point normal (central
    differences, as argoverse-api's `centerline_to_polygon`), which is how the released
    `*_halluc_bbox_table.npy` was built.
    """
    c = np.asarray(centerline, dtype=np.float64)
    if c.shape[0] < 2:
        return np.array([c[0, 0] - half_width, c[0, 1] - half_width,
                         c[0, 0] + half_width, c[0, 1] + half_width])
    tangent = np.gradient(c, axis=0)
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) / np.maximum(norm, 1e-12)
    poly = np.concatenate([c + half_width * normal, c - half_width * normal])
    return np.concatenate([poly.min(axis=0), poly.max(axis=0)])


@dataclass
class CityMap:
    """A city's vector map in table order, with columnar arrays for vectorised queries.

    Row r of every array is lane `lane_ids[r]`, the row order of the released
    `*_tableidx_to_laneid_map.json` / `*_halluc_bbox_table.npy`. Topology arrays hold row indices;
    references to lanes missing from the map (pruned maps have some) become -1 / are dropped there,
    but `segments` keeps the ids as written.
    """

    city: City | Av2City
    segments: tuple[LaneSegment, ...]
    halluc_bbox: np.ndarray  # (L, 4) float64
    source: str = ""
    lane_ids: np.ndarray = field(init=False)  # (L,) int64
    row_of: dict[int, int] = field(init=False)
    centerline_offsets: np.ndarray = field(init=False)  # (L + 1,) int64
    centerline_points: np.ndarray = field(init=False)  # (P, 2) float64
    turn: np.ndarray = field(init=False)  # (L,) int8 TurnDirection codes
    has_traffic_control: np.ndarray = field(init=False)  # (L,) bool
    is_intersection: np.ndarray = field(init=False)  # (L,) bool
    left: np.ndarray = field(init=False)  # (L,) int32 row of the left neighbour or -1
    right: np.ndarray = field(init=False)  # (L,) int32
    pre_offsets: np.ndarray = field(init=False)  # CSR over rows: predecessors of row r are
    pre_rows: np.ndarray = field(init=False)  # pre_rows[pre_offsets[r]:pre_offsets[r + 1]]
    suc_offsets: np.ndarray = field(init=False)
    suc_rows: np.ndarray = field(init=False)
    #: Largest width + height of a lane's table bbox: growing a query box by this much catches
    #: every lane whose centerline could reach the box in any rotated frame.
    max_lane_extent: float = field(init=False)

    def __post_init__(self) -> None:
        segs = self.segments
        self.lane_ids = np.array([s.id for s in segs], dtype=np.int64)
        self.row_of = {int(i): r for r, i in enumerate(self.lane_ids)}
        lengths = np.array([len(s.centerline) for s in segs], dtype=np.int64)
        self.centerline_offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self.centerline_points = (
            np.concatenate([s.centerline for s in segs]).astype(np.float64)
            if segs else np.zeros((0, 2))
        )
        self.turn = np.array([int(s.turn_direction) for s in segs], dtype=np.int8)
        self.has_traffic_control = np.array([s.has_traffic_control for s in segs], dtype=bool)
        self.is_intersection = np.array([s.is_intersection for s in segs], dtype=bool)
        row = self.row_of.get
        self.left = np.array([row(s.l_neighbor_id, -1) if s.l_neighbor_id is not None else -1
                              for s in segs], dtype=np.int32)
        self.right = np.array([row(s.r_neighbor_id, -1) if s.r_neighbor_id is not None else -1
                               for s in segs], dtype=np.int32)
        self.pre_offsets, self.pre_rows = self._csr([s.predecessors for s in segs])
        self.suc_offsets, self.suc_rows = self._csr([s.successors for s in segs])
        self.halluc_bbox = b = np.asarray(self.halluc_bbox, dtype=np.float64).reshape(-1, 4)
        extent = b[:, 2] - b[:, 0] + b[:, 3] - b[:, 1]
        self.max_lane_extent = float(extent.max()) if b.size else 0.0

    def _csr(self, lists: Sequence[tuple[int, ...]]) -> tuple[np.ndarray, np.ndarray]:
        rows = [[self.row_of[i] for i in ids if i in self.row_of] for ids in lists]
        offsets = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
        flat = np.fromiter((r for rs in rows for r in rs), dtype=np.int32, count=int(offsets[-1]))
        return offsets, flat

    @classmethod
    def from_segments(
        cls, city: City | Av2City, segments: Sequence[LaneSegment], source: str = ""
    ) -> CityMap:
        """Build a map whose bbox table is hallucinated from the centerlines (no table files)."""
        bbox = np.array([halluc_bbox(s.centerline) for s in segments]).reshape(-1, 4)
        return cls(city=city, segments=tuple(segments), halluc_bbox=bbox, source=source)

    @property
    def num_lanes(self) -> int:
        return len(self.segments)

    def centerline(self, row: int) -> np.ndarray:
        return self.centerline_points[self.centerline_offsets[row]:self.centerline_offsets[row + 1]]

    def segment(self, lane_id: int) -> LaneSegment:
        return self.segments[self.row_of[lane_id]]

    def rows_in_box(self, x_min: float, y_min: float, x_max: float, y_max: float) -> np.ndarray:
        """Table rows (ascending) whose hallucinated bbox overlaps the box (closed intervals)."""
        b = self.halluc_bbox
        hit = (b[:, 0] <= x_max) & (b[:, 2] >= x_min) & (b[:, 1] <= y_max) & (b[:, 3] >= y_min)
        return np.flatnonzero(hit)

    def rows_near(self, x: float, y: float, radius: float) -> np.ndarray:
        """Rows whose bbox overlaps the square [x ± radius] × [y ± radius] (the reference query)."""
        return self.rows_in_box(x - radius, y - radius, x + radius, y + radius)
