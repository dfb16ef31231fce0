"""One scene's preprocessing outputs, combined, and their mapping onto shard columns (no file
I/O: `pipeline/shards.py` owns the format and the writer)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from ..shards import NUM_SCALES, V1_LAYOUT, ShardLayout, scenes_table
from ..types import Av2City, City, CityMap, ForecastingSequence
from .config import PreprocessConfig
from .d2i import d2i_labels
from .lane_graph import LaneGraph, build_lane_graph
from .scene import SceneActors, normalise_scene


@dataclass(frozen=True)
class SceneRecord:
    """Everything preprocessing computes for one sequence."""

    seq_id: int
    city: City | Av2City
    orig: np.ndarray  # (2,) float64 world origin of the scene frame
    theta: float  # scene-frame rotation, radians (p_scene = R(θ)(p_world − orig))
    actors: SceneActors
    graph: LaneGraph
    d2i: np.ndarray  # (N,) int16 lane-level hops to the nearest intersection, −1 = none
    #: The sequence's dataset-specific extras: scene strings, and per *kept* actor (A,) codes.
    scene_attrs: Mapping[str, str] = field(default_factory=dict)
    actor_attrs: Mapping[str, np.ndarray] = field(default_factory=dict)


def preprocess_scene(seq: ForecastingSequence, city_map: CityMap, cfg: PreprocessConfig,
                     with_future: bool) -> SceneRecord:
    """Normalise the scene, build its lane graph and d2i labels."""
    actors = normalise_scene(seq, cfg, with_future)
    graph = build_lane_graph(city_map, actors.orig, actors.theta, cfg)
    return SceneRecord(seq_id=seq.seq_id, city=seq.city, orig=actors.orig, theta=actors.theta,
                       actors=actors, graph=graph, d2i=d2i_labels(graph),
                       scene_attrs=seq.scene_attrs,
                       actor_attrs={k: np.take(v, actors.track_idcs)
                                    for k, v in seq.track_attrs.items()})


def record_arrays(rec: SceneRecord) -> dict[str, np.ndarray | None]:
    """The arrays of one scene, keyed by shard column name (shapes: `shards.ARRAY_COLUMNS`)."""
    a, g = rec.actors, rec.graph
    if len(g.pre) != NUM_SCALES:
        raise ValueError(f"shards store {NUM_SCALES} dilation scales, record has {len(g.pre)}")
    out: dict[str, np.ndarray | None] = {
        "object_types": a.object_types, "feats": a.feats, "ctrs": a.ctrs,
        "future": a.future, "future_valid": a.future_valid,
        "lane_ids": g.lane_ids, "node_ctrs": g.ctrs, "node_feats": g.feats, "turn": g.turn,
        "control": g.control, "intersect": g.intersect, "lane_idcs": g.lane_idcs, "d2i": rec.d2i,
        "pre_pairs": g.pre_pairs, "suc_pairs": g.suc_pairs,
        "left_pairs": g.left_pairs, "right_pairs": g.right_pairs, "left": g.left, "right": g.right,
    }
    for s in range(NUM_SCALES):
        out[f"pre_{s}"], out[f"suc_{s}"] = g.pre[s], g.suc[s]
    return out


def records_table(records: Sequence[SceneRecord], track_ids: Sequence[Sequence[str]],
                  layout: ShardLayout = V1_LAYOUT) -> pa.Table:
    """One shard row group from preprocessed scenes and their kept actors' TRACK_IDs; the
    layout's optional columns come from the records' `scene_attrs` / `actor_attrs`."""
    arrays = [{**record_arrays(rec), **{n: rec.actor_attrs[n] for n in layout.actor_attrs},
               "track_ids": ids}
              for rec, ids in zip(records, track_ids, strict=True)]
    return scenes_table({"seq_id": [r.seq_id for r in records],
                         "city": [r.city.value for r in records],
                         "orig": [r.orig for r in records],
                         "theta": [r.theta for r in records],
                         **{n: [r.scene_attrs[n] for r in records] for n in layout.scene_attrs}},
                        arrays, layout)
