"""Distance-to-intersection labels (docs/labels.md#distance-to-intersection): lane BFS hops."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .lane_graph import LaneGraph


def lane_hops(num_lanes: int, pairs: Sequence[np.ndarray], sources: np.ndarray) -> np.ndarray:
    """Hop count (int16) of every lane from the nearest source lane, −1 where unreachable.

    `pairs`: (P, 2) lane-index arrays, used as undirected edges; `sources`: (L,) bool.
    Frontier BFS over the edge list; edges into reached lanes are dropped as it goes, so the
    cost is O(P) per hop whatever L is (a batch of scenes is one disconnected graph).
    """
    p = np.concatenate([np.asarray(q, dtype=np.int64).reshape(-1, 2) for q in pairs])
    dst = np.concatenate([p[:, 0], p[:, 1]])  # dst receives from src
    src = np.concatenate([p[:, 1], p[:, 0]])
    hops = np.full(num_lanes, -1, dtype=np.int16)
    seen = np.asarray(sources, dtype=bool).copy()
    hops[seen] = 0
    frontier, h = seen.copy(), 0
    while True:
        open_ = ~np.take(seen, dst)
        dst, src = dst[open_], src[open_]
        new = np.zeros(num_lanes, dtype=bool)
        new[dst[np.take(frontier, src)]] = True
        if not new.any():
            return hops
        h += 1
        hops[new] = h
        seen |= new
        frontier = new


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
