"""Distance-to-intersection labels (docs/labels.md#distance-to-intersection): lane BFS hops."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .lane_graph import LaneGraph


def lane_hops(num_lanes: int, pairs: Sequence[np.ndarray], sources: np.ndarray) -> np.ndarray:
    """Hop count (int16) of every lane from the nearest source lane, −1 where unreachable.

    `pairs`: (P, 2) lane-index arrays, used as undirected edges; `sources`: (L,) bool.
    Frontier BFS on a dense adjacency (L is a scene's lane count, ~100s).
    """
    adj = np.zeros((num_lanes, num_lanes), dtype=np.float32)
    p = np.concatenate([np.asarray(q, dtype=np.int64).reshape(-1, 2) for q in pairs])
    adj[p[:, 0], p[:, 1]] = 1.0
    adj[p[:, 1], p[:, 0]] = 1.0
    hops = np.full(num_lanes, -1, dtype=np.int16)
    seen = np.asarray(sources, dtype=bool).copy()
    hops[seen] = 0
    frontier, h = seen.astype(np.float32), 0
    while True:
        new = (frontier @ adj > 0) & ~seen
        if not new.any():
            return hops
        h += 1
        hops[new] = h
        seen |= new
        frontier = new.astype(np.float32)


def d2i_labels(graph: LaneGraph) -> np.ndarray:
    """Per-node (N,) int16 hop distance of the node's lane to the nearest intersection lane.

    Graph: undirected union of the pre, suc, left and right lane pairs; sources: lanes with
    is_intersection (hop 0), read from the nodes (a lane without nodes is never a source).
    Unreachable nodes, and every node of a scene without intersections, get −1.
    """
    sources = np.zeros(graph.num_lanes, dtype=bool)
    sources[graph.lane_idcs[graph.intersect]] = True
    hops = lane_hops(graph.num_lanes, [graph.pre_pairs, graph.suc_pairs, graph.left_pairs,
                                       graph.right_pairs], sources)
    return np.take(hops, graph.lane_idcs)
