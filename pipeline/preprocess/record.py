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
from .lane_graph import LaneGraph, MapQuery, build_lane_graphs
from .scene import SceneActors, normalise_scenes, scene_frame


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
    return preprocess_scenes([seq], [city_map], cfg, with_future)[0]


#: Scenes per vectorised pass: enough to amortise numpy's per-call cost, few enough that a
#: pass's left/right candidate pairs (~8k per dense scene) stay in cache.
CHUNK = 8


def preprocess_scenes(seqs: Sequence[ForecastingSequence],
                      city_maps: Sequence[CityMap | MapQuery],
                      cfg: PreprocessConfig, with_future: bool,
                      frames: Sequence[tuple[np.ndarray, float]] | None = None
                      ) -> list[SceneRecord]:
    """`preprocess_scene` of many sequences (scene i on map `city_maps[i]`, or its `MapQuery`,
    which makes the lane query cheaper), in input order.

    Scenes on the same map go through `normalise_scenes`, `build_lane_graphs` and `d2i_labels`
    together, `CHUNK` at a time; the records equal `preprocess_scene`'s one by one. `frames`:
    the sequences' `scene_frame`s if already known. Raises the first sequence's DataError.
    """
    if frames is None:
        frames = [scene_frame(seq, cfg) for seq in seqs]
    out: list[SceneRecord | None] = [None] * len(seqs)
    by_map: dict[int, list[int]] = {}
    for i, m in enumerate(city_maps):
        by_map.setdefault(id(m), []).append(i)
    for idx in by_map.values():
        city_map = city_maps[idx[0]]
        for lo in range(0, len(idx), CHUNK):
            part = idx[lo:lo + CHUNK]
            actors = normalise_scenes([seqs[i] for i in part], cfg, with_future,
                                      [frames[i] for i in part])
            graphs = build_lane_graphs(city_map, np.array([a.orig for a in actors]),
                                       np.array([a.theta for a in actors]), cfg)
            d2i = d2i_labels(graphs.graph)
            nb = graphs.node_base
            for k, (i, a, g) in enumerate(zip(part, actors, graphs.scenes(), strict=True)):
                seq = seqs[i]
                out[i] = SceneRecord(seq_id=seq.seq_id, city=seq.city, orig=a.orig,
                                     theta=a.theta, actors=a, graph=g, d2i=d2i[nb[k]:nb[k + 1]],
                                     scene_attrs=seq.scene_attrs,
                                     actor_attrs={n: np.take(v, a.track_idcs)
                                                  for n, v in seq.track_attrs.items()})
    return out  # type: ignore[return-value]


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
