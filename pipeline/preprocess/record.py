"""One scene's preprocessing outputs, combined (no file I/O)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..types import City, CityMap, ForecastingSequence
from .config import PreprocessConfig
from .d2i import d2i_labels
from .lane_graph import LaneGraph, build_lane_graph
from .scene import SceneActors, normalise_scene


@dataclass(frozen=True)
class SceneRecord:
    """Everything preprocessing computes for one sequence."""

    seq_id: int
    city: City
    orig: np.ndarray  # (2,) float64 world origin of the scene frame
    theta: float  # scene-frame rotation, radians (p_scene = R(θ)(p_world − orig))
    actors: SceneActors
    graph: LaneGraph
    d2i: np.ndarray  # (N,) int16 lane-level hops to the nearest intersection, −1 = none


def preprocess_scene(seq: ForecastingSequence, city_map: CityMap, cfg: PreprocessConfig,
                     with_future: bool) -> SceneRecord:
    """Normalise the scene, build its lane graph and d2i labels."""
    actors = normalise_scene(seq, cfg, with_future)
    graph = build_lane_graph(city_map, actors.orig, actors.theta, cfg)
    return SceneRecord(seq_id=seq.seq_id, city=seq.city, orig=actors.orig, theta=actors.theta,
                       actors=actors, graph=graph, d2i=d2i_labels(graph))
