"""Per-scene preprocessing: normalisation, lane graph, pseudo-labels (pure compute, no I/O)."""

from .config import PreprocessConfig
from .d2i import d2i_labels, lane_hops
from .lane_graph import (
    LaneGraph,
    LaneGraphs,
    MapQuery,
    build_lane_graph,
    build_lane_graphs,
    dilated_edges,
)
from .record import SceneRecord, preprocess_scene, preprocess_scenes
from .scene import (
    SceneActors,
    normalise_scene,
    normalise_scenes,
    scene_frame,
    scene_rotation,
    to_scene,
    to_world,
)

__all__ = [
    "LaneGraph", "LaneGraphs", "MapQuery", "PreprocessConfig", "SceneActors", "SceneRecord",
    "build_lane_graph", "build_lane_graphs", "d2i_labels", "dilated_edges", "lane_hops",
    "normalise_scene", "normalise_scenes", "preprocess_scene", "preprocess_scenes",
    "scene_frame", "scene_rotation", "to_scene", "to_world",
]
