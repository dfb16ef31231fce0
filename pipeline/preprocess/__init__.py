"""Per-scene preprocessing: normalisation, lane graph, pseudo-labels (pure compute, no I/O)."""

from .config import PreprocessConfig
from .d2i import d2i_labels, lane_hops
from .lane_graph import LaneGraph, build_lane_graph, dilated_edges
from .record import SceneRecord, preprocess_scene
from .scene import SceneActors, normalise_scene, scene_rotation, to_scene, to_world

__all__ = [
    "LaneGraph", "PreprocessConfig", "SceneActors", "SceneRecord", "build_lane_graph",
    "d2i_labels", "dilated_edges", "lane_hops", "normalise_scene", "preprocess_scene",
    "scene_rotation", "to_scene", "to_world",
]
