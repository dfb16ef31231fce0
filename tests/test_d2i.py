"""d2i labels (docs/labels.md#distance-to-intersection) against networkx multi-source BFS."""

from __future__ import annotations

from dataclasses import replace

import networkx as nx
import numpy as np
import pytest

from ssl_lanes.pipeline.preprocess import PreprocessConfig, build_lane_graph, d2i_labels, lane_hops
from ssl_lanes.pipeline.types import CityMap
from ssl_lanes.testing import random_city_map, tiny_map

CFG = PreprocessConfig()


def nx_hops(num_lanes: int, pairs: np.ndarray, sources: np.ndarray) -> list[int]:
    g = nx.Graph()
    g.add_nodes_from(range(num_lanes))
    g.add_edges_from(map(tuple, pairs.tolist()))
    src = np.flatnonzero(sources).tolist()
    dist = nx.multi_source_dijkstra_path_length(g, src) if src else {}
    return [dist.get(i, -1) for i in range(num_lanes)]


def test_tiny_map_hops() -> None:
    g = build_lane_graph(tiny_map(), np.zeros(2), 0.0, CFG)
    # lanes A B C D E G H: D is the intersection; B, E (pre/suc) and C (C's left is D) are 1 hop,
    # A (left B, successor C) 2 hops; G and H are isolated
    assert d2i_labels(g).tolist() == [2, 2, 2, 1, 1, 1, 1, 0, 0, 0, 1, -1, -1, -1]
    assert d2i_labels(g).dtype == np.int16


def test_no_intersection_means_all_unlabelled() -> None:
    m = tiny_map()
    m = CityMap.from_segments(m.city, [replace(s, is_intersection=False) for s in m.segments])
    g = build_lane_graph(m, np.zeros(2), 0.0, CFG)
    assert d2i_labels(g).tolist() == [-1] * g.num_nodes


@pytest.mark.parametrize("seed", range(30))
def test_lane_hops_match_networkx(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    # sparse random edges: several components, some isolated lanes
    pairs = rng.integers(0, n, size=(int(rng.integers(0, n + 5)), 2))
    sources = rng.random(n) < (0.0 if seed % 5 == 0 else rng.uniform(0.02, 0.3))
    split = int(rng.integers(0, len(pairs) + 1))
    got = lane_hops(n, [pairs[:split], pairs[split:]], sources)
    assert got.dtype == np.int16
    assert got.tolist() == nx_hops(n, pairs, sources)
    if not sources.any():
        assert (got == -1).all()


@pytest.mark.parametrize("seed", range(6))
def test_d2i_on_random_maps_matches_networkx_over_map_topology(seed: int) -> None:
    """Lane graph rebuilt from the map's segment id lists (not from the graph's pairs)."""
    rng = np.random.default_rng(seed)
    m = random_city_map(rng, n_streets=3, block=60.0, pieces=3, turn_prob=0.5,
                        drop_ref=0.3 if seed % 2 else 0.0)
    orig = m.centerline_points[rng.integers(len(m.centerline_points))]
    g = build_lane_graph(m, orig, float(rng.uniform(-np.pi, np.pi)), CFG)
    local = {int(i): k for k, i in enumerate(g.lane_ids)}
    nxg = nx.Graph()
    nxg.add_nodes_from(range(g.num_lanes))
    for k, row in enumerate(g.lane_rows):
        s = m.segments[row]
        for other in (*s.predecessors, *s.successors, s.l_neighbor_id, s.r_neighbor_id):
            if other in local:
                nxg.add_edge(k, local[other])
    src = [k for k, row in enumerate(g.lane_rows) if m.segments[row].is_intersection]
    dist = nx.multi_source_dijkstra_path_length(nxg, src)
    want = [dist.get(int(k), -1) for k in g.lane_idcs]
    got = d2i_labels(g)
    assert got.tolist() == want
    assert got.max() >= 2 and (got == 0).any()
