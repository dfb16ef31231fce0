"""Argoverse 2 scenario files (`scenario_<id>.parquet`) → `ForecastingSequence`.

One file is one 11 s scenario at 10 Hz: one row per (track, timestep) with the columns of
`REQUIRED_COLUMNS` (av2 also writes heading, velocity_x/y, map_id and slice_id, which are not
read). The step of a row is its `timestep`. Tracks are numbered focal track first (the AGENT),
then the others sorted by `track_id`; `object_types` holds the role (AGENT, AV for the track
`AV`, OTHERS), `track_attrs` the AV2 `object_type` (`object_classes`) and `object_category`
(`categories`) codes, `scene_attrs` the `scenario_id`. The integer `seq_id` the shards key on is
`scenario_seq_id(scenario_id)`.

A file is rejected (one `DataError` naming it) when it is not Parquet, lacks a required column,
has nulls or non-finite positions, more than one value of a per-scenario column, an id other
than its file name's, an unknown city / object type / category, a timestep outside
[0, num_timestamps), a (track, timestep) given twice, a track whose type or category changes, or
no row of its `focal_track_id`.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ssl_lanes.errors import DataError

from ..constants import MAX_ABS_COORD
from ..types import Av2City, Av2ObjectType, ForecastingSequence, ObjectType, TrackCategory

OBS_STEPS = 50  # 5 s observed
PRED_STEPS = 60  # 6 s future
TOTAL_STEPS = OBS_STEPS + PRED_STEPS
AV_TRACK = "AV"
REQUIRED_COLUMNS = (
    "observed", "track_id", "object_type", "object_category", "timestep", "position_x",
    "position_y", "scenario_id", "start_timestamp", "end_timestamp", "num_timestamps",
    "focal_track_id", "city",
)
_PER_SCENARIO = ("scenario_id", "focal_track_id", "city", "num_timestamps", "start_timestamp",
                 "end_timestamp")
_TYPE_CODES = {t.name.lower(): int(t) for t in Av2ObjectType}
_CITIES = {c.value: c for c in Av2City}


def scenario_seq_id(scenario_id: str) -> int:
    """The int64 key of a scenario: the first 63 bits of BLAKE2b-64 of its id (non-negative)."""
    digest = hashlib.blake2b(scenario_id.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") >> 1


def _column(table: pa.Table, name: str, typ: pa.DataType, source: str) -> np.ndarray:
    col = table.column(name)
    if col.null_count:
        row = int(pc.index(pc.is_null(col), True).as_py())
        raise DataError(source, f"row {row}: {name} is null")
    try:
        col = pc.cast(col, typ, safe=True)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
        raise DataError(source, f"column {name} is {table.schema.field(name).type}, expected "
                                f"{typ} ({e})") from None
    return col.to_numpy()


def _single(table: pa.Table, name: str, source: str) -> object:
    col = table.column(name)
    if col.null_count:
        raise DataError(source, f"{name} is null")
    values = pc.unique(col)
    if len(values) != 1:
        raise DataError(source, f"{name} has {len(values)} distinct values, expected one per "
                                "scenario")
    return values[0].as_py()


def _codes(values: np.ndarray, names: dict[str, int], column: str, source: str) -> np.ndarray:
    uniq, inverse = np.unique(values.astype(str), return_inverse=True)
    codes = np.array([names.get(u, -1) for u in uniq], dtype=np.int64)
    if (codes < 0).any():
        bad = uniq[codes < 0][0]
        row = int(np.flatnonzero(values.astype(str) == bad)[0])
        raise DataError(source, f"row {row}: unknown {column} {bad!r} (expected "
                                f"{', '.join(names)})")
    return codes[inverse]


def parse_scenario(data: bytes, source: str, scenario_id: str | None = None,
                   test: bool = False) -> ForecastingSequence:
    """Parse one scenario file (raises `DataError` naming `source`).

    `scenario_id`: the id its folder / file name says (checked against the file); `test`: the
    test split, whose files hold the observed steps only (train/val need 110 timestamps).
    """
    try:
        pf = pq.ParquetFile(pa.BufferReader(data))
        missing = [c for c in REQUIRED_COLUMNS if c not in pf.schema_arrow.names]
        if missing:
            raise DataError(source, f"missing column(s) {', '.join(missing)}")
        table = pf.read(columns=list(REQUIRED_COLUMNS))
    except (pa.ArrowInvalid, OSError) as e:
        raise DataError(source, f"not a readable Parquet file (truncated or corrupt?): "
                                f"{str(e)[:200]}") from None
    if table.num_rows == 0:
        raise DataError(source, "no rows")
    sid, focal, city_name, num_ts, start, end = (_single(table, c, source) for c in _PER_SCENARIO)
    if scenario_id is not None and sid != scenario_id:
        raise DataError(source, f"scenario_id {sid!r} differs from the file name's "
                                f"{scenario_id!r}")
    city = _CITIES.get(city_name)  # type: ignore[arg-type]
    if city is None:
        raise DataError(source, f"unknown city {city_name!r} (expected {', '.join(_CITIES)})")
    if not isinstance(num_ts, int) or (num_ts < OBS_STEPS if test else num_ts != TOTAL_STEPS):
        want = f"at least {OBS_STEPS}" if test else str(TOTAL_STEPS)
        raise DataError(source, f"num_timestamps is {num_ts!r}, expected {want}")

    step = _column(table, "timestep", pa.int64(), source)
    bad = np.flatnonzero((step < 0) | (step >= num_ts))
    if bad.size:
        raise DataError(source, f"row {int(bad[0])}: timestep {int(step[bad[0]])} outside "
                                f"[0, {num_ts})")
    x = _column(table, "position_x", pa.float64(), source)
    y = _column(table, "position_y", pa.float64(), source)
    bad = np.flatnonzero(~(np.abs(x) <= MAX_ABS_COORD) | ~(np.abs(y) <= MAX_ABS_COORD))
    if bad.size:
        raise DataError(source, f"row {int(bad[0])}: position ({float(x[bad[0]])!r}, "
                                f"{float(y[bad[0]])!r}) "
                                f"not finite or outside |x|, |y| <= {MAX_ABS_COORD:.0f} m")
    kind = _codes(_column(table, "object_type", pa.string(), source), _TYPE_CODES,
                  "object_type", source)
    category = _column(table, "object_category", pa.int64(), source)
    bad = np.flatnonzero((category < 0) | (category > max(TrackCategory)))
    if bad.size:
        raise DataError(source, f"row {int(bad[0])}: object_category {int(category[bad[0]])} "
                                f"is not a track category (0..{int(max(TrackCategory))})")
    _column(table, "observed", pa.bool_(), source)

    track_names = _column(table, "track_id", pa.string(), source).astype(str)
    names, row_code = np.unique(track_names, return_inverse=True)
    hit = np.flatnonzero(names == focal)
    if hit.size == 0:
        raise DataError(source, f"no focal track: focal_track_id {focal!r} has no rows")
    # focal first, then the others in sorted track_id order
    rank = np.arange(names.size) + 1
    rank[hit[0]] = 0
    rank[hit[0] + 1:] -= 1
    row_track = rank[row_code]
    order = np.lexsort((step, row_track))
    t_s, s_s = row_track[order], step[order]
    dup = np.flatnonzero((t_s[1:] == t_s[:-1]) & (s_s[1:] == s_s[:-1]))
    if dup.size:
        r = int(order[dup[0] + 1])
        raise DataError(source, f"row {r}: track {track_names[r]!r} has two rows at timestep "
                                f"{int(step[r])}")
    starts = np.r_[0, np.flatnonzero(t_s[1:] != t_s[:-1]) + 1]
    for values, column in ((kind[order], "object_type"), (category[order], "object_category")):
        lo, hi = np.minimum.reduceat(values, starts), np.maximum.reduceat(values, starts)
        if (lo != hi).any():
            name = names[np.argsort(rank)][int(np.flatnonzero(lo != hi)[0])]
            raise DataError(source, f"track {name!r} has more than one {column}")
    track_ids = tuple(names[np.argsort(rank)].tolist())
    roles = np.full(len(track_ids), int(ObjectType.OTHERS), dtype=np.int8)
    roles[0] = ObjectType.AGENT
    roles[1:][np.array(track_ids[1:]) == AV_TRACK] = ObjectType.AV
    return ForecastingSequence(
        seq_id=scenario_seq_id(sid), city=city, source=source,
        timestamps=np.linspace(float(start), float(end), num_ts) * 1e-9,
        track_ids=track_ids, object_types=roles,
        row_track=t_s.astype(np.int32), row_step=s_s.astype(np.int16),
        xy=np.stack([x[order], y[order]], axis=1),
        track_attrs={"object_classes": kind[order][starts].astype(np.int8),
                     "categories": category[order][starts].astype(np.int8)},
        scene_attrs={"scenario_id": sid},
    )
