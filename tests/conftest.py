"""Shared fixtures: a hand-built tiny map, hand-built sequences, and a tmp dataset root."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from ssl_lanes.pipeline.argoverse.forecasting import write_forecasting_csv
from ssl_lanes.pipeline.argoverse.map_files import clear_map_cache, write_map_files
from ssl_lanes.pipeline.constants import AV_TRACK_ID, MAP_DIR, SPLIT_DIRS
from ssl_lanes.pipeline.types import (
    City,
    CityMap,
    ForecastingSequence,
    LaneSegment,
    TurnDirection,
)

SequenceFactory = Callable[..., ForecastingSequence]


def _lane(lane_id: int, points: list[tuple[float, float]], **kw: object) -> LaneSegment:
    fields: dict = dict(has_traffic_control=False, turn_direction=TurnDirection.NONE,
                        is_intersection=False, l_neighbor_id=None, r_neighbor_id=None)
    fields.update(kw)
    return LaneSegment(id=lane_id, centerline=np.array(points, dtype=np.float64), **fields)


@pytest.fixture
def tiny_segments() -> list[LaneSegment]:
    """Five lanes: two parallel neighbours (10 → 11, sharing endpoints with 12), a left turn in
    an intersection, and references to a pruned lane 999 (absent from the map)."""
    return [
        _lane(10, [(0.0, 0.0), (5.0, 0.0), (10.0, 0.0)], l_neighbor_id=20, successors=(11,),
              predecessors=(999,)),
        _lane(11, [(10.0, 0.0), (20.0, 0.125)], predecessors=(10,), successors=(12, 13)),
        _lane(12, [(20.0, 0.125), (30.0, 0.25), (40.0, -0.5)], has_traffic_control=True,
              predecessors=(11,)),
        _lane(13, [(20.0, 0.125), (25.0, 5.0), (25.5, 12.75)], turn_direction=TurnDirection.LEFT,
              is_intersection=True, predecessors=(11,), r_neighbor_id=999),
        _lane(20, [(0.0, 3.8), (10.0, 3.8)], r_neighbor_id=10,
              turn_direction=TurnDirection.RIGHT),
    ]


@pytest.fixture
def sequence_factory() -> SequenceFactory:
    """Factory of hand-built sequences: AGENT and AV at every step, two OTHERS with gaps."""

    def make(seq_id: int, city: City = City.PIT, steps: int = 50) -> ForecastingSequence:
        t = 315969904.5 + 0.1 * np.arange(steps) + 1e-3 * seq_id
        track_ids = ("00000000-0000-0000-0000-0000000a9e47", AV_TRACK_ID,
                     "00000000-0000-0000-0000-0000000b0001", "00000000-0000-0000-0000-0000000c0002")
        types = np.array([0, 1, 2, 2], dtype=np.int8)
        steps_of = [np.arange(steps), np.arange(steps), np.arange(3, steps // 2),
                    np.r_[0:5, 8:steps]]
        row_track = np.concatenate([np.full(len(s), k) for k, s in enumerate(steps_of)])
        row_step = np.concatenate(steps_of)
        xy = np.stack([2570.1289062 + 1.25 * row_step + 7.0 * row_track,
                       1253.2581787 - 0.5 * row_step + seq_id], axis=1)
        return ForecastingSequence(
            seq_id=seq_id, city=city, source=f"{seq_id}.csv", timestamps=t, track_ids=track_ids,
            object_types=types, row_track=row_track.astype(np.int32),
            row_step=row_step.astype(np.int16), xy=xy)

    return make


@pytest.fixture(autouse=True)
def _fresh_map_cache() -> None:
    clear_map_cache()


@pytest.fixture
def dataset_root(tmp_path: Path, tiny_segments: list[LaneSegment],
                 sequence_factory: SequenceFactory) -> Path:
    """A root with both cities' map files and folder splits: train ids 2, 10, 100 (MIA, PIT, PIT),
    val id 7 (MIA), test id 3 (PIT, 20 steps)."""
    root = tmp_path / "argoverse"
    for city in City:
        write_map_files(root / MAP_DIR, CityMap.from_segments(city, tiny_segments))
    for split, ids, cities, steps in (("train", (2, 10, 100), ("MIA", "PIT", "PIT"), 50),
                                      ("val", (7,), ("MIA",), 50), ("test", (3,), ("PIT",), 20)):
        folder = root / SPLIT_DIRS[split]
        folder.mkdir(parents=True)
        for i, c in zip(ids, cities, strict=True):
            write_forecasting_csv(folder / f"{i}.csv", sequence_factory(i, City(c), steps))
    return root
