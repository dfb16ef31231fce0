"""Lane graph (docs/format.md#lane-graph): literal tiny map, oracles on random maps, invariance."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from ssl_lanes.pipeline.preprocess import (
    LaneGraph,
    MapQuery,
    PreprocessConfig,
    build_lane_graph,
    dilated_edges,
    preprocess_scene,
    preprocess_scenes,
    to_scene,
)
from ssl_lanes.pipeline.preprocess.record import record_arrays
from ssl_lanes.pipeline.types import City, CityMap, LaneSegment, ObjectType
from ssl_lanes.testing import lane, make_sequence, random_city_map, random_sequence, tiny_map

CFG = PreprocessConfig()


def tiny_graph() -> LaneGraph:
    return build_lane_graph(tiny_map(), np.zeros(2), 0.0, CFG)


def edges(a: np.ndarray) -> list[list[int]]:
    assert a.dtype == np.int32 and a.ndim == 2 and a.shape[1] == 2
    return a.tolist()


# --- the hand-built map, every output written out ---------------------------------------------

def test_tiny_map_lanes_and_nodes() -> None:
    g = tiny_graph()
    assert g.lane_rows.tolist() == [0, 2, 3, 4, 5, 6, 7]  # F (row 1) far, I (row 8) outside
    assert g.lane_ids.tolist() == [10, 20, 30, 40, 50, 70, 80]
    assert g.lane_offsets.tolist() == [0, 3, 5, 7, 10, 11, 12, 14]
    assert g.lane_idcs.tolist() == [0, 0, 0, 1, 1, 2, 2, 3, 3, 3, 4, 5, 6, 6]
    assert g.ctrs.dtype == np.float32 and g.feats.dtype == np.float32
    np.testing.assert_allclose(g.ctrs, [
        [-7, 0], [-1, 0], [6, 0],  # A
        [-5, 3.5], [5, 3.5],  # B
        [13, 0], [17.5, 0],  # C
        [12, 3.75], [15.25, 5.5], [17, 8.5],  # D
        [17.5, 15],  # E
        [10, -20],  # G
        [100, -30], [110, -30],  # H, kept whole past x = 100
    ])
    np.testing.assert_allclose(g.feats, [
        [6, 0], [6, 0], [8, 0], [10, 0], [10, 0], [6, 0], [3, 0],
        [4, 0.5], [2.5, 3], [1, 3], [0, 10], [-20, 0], [10, 0], [10, 0],
    ])
    assert g.turn.tolist() == [[False, False]] * 7 + [[True, False]] * 3 + [[False, False]] \
        + [[False, True]] + [[False, False]] * 2
    assert g.intersect.tolist() == [False] * 7 + [True] * 3 + [False] * 4
    assert g.control.tolist() == g.intersect.tolist()


def test_tiny_map_lane_pairs() -> None:
    g = tiny_graph()
    assert edges(g.pre_pairs) == [[2, 0], [3, 1], [4, 3]]  # A's predecessor F is not kept
    assert edges(g.suc_pairs) == [[0, 2], [1, 3], [3, 4]]
    assert edges(g.left_pairs) == [[0, 1], [2, 3]]
    assert edges(g.right_pairs) == [[1, 0]]


def test_tiny_map_pre_suc_and_dilation() -> None:
    g = tiny_graph()
    assert len(g.pre) == len(g.suc) == CFG.num_scales
    # chains in driving order: 0 1 2 | 5 6 (A → C) and 3 4 | 7 8 9 | 10 (B → D → E), 12 13 (H)
    assert edges(g.pre[0]) == [[1, 0], [2, 1], [4, 3], [5, 2], [6, 5], [7, 4], [8, 7], [9, 8],
                               [10, 9], [13, 12]]
    assert edges(g.suc[0]) == [[0, 1], [1, 2], [2, 5], [3, 4], [4, 7], [5, 6], [7, 8], [8, 9],
                               [9, 10], [12, 13]]
    assert edges(g.pre[1]) == [[2, 0], [5, 1], [6, 2], [7, 3], [8, 4], [9, 7], [10, 8]]
    assert edges(g.suc[1]) == [[0, 2], [1, 5], [2, 6], [3, 7], [4, 8], [7, 9], [8, 10]]
    assert edges(g.pre[2]) == [[6, 0], [9, 3], [10, 4]]
    assert edges(g.suc[2]) == [[0, 6], [3, 9], [4, 10]]
    for k in range(3, CFG.num_scales):
        assert g.pre[k].shape == g.suc[k].shape == (0, 2)


def test_tiny_map_left_right() -> None:
    g = tiny_graph()
    # A's nodes: nearest of B ∪ suc(B) = D; n1 (−1, 0) is 5.3 m from n3, 6.9 m from n4.
    # C's left is D: n5 → n7 (3.9 m, 7°); n6's nearest is n8 (5.94 m) but 50° off → no edge.
    assert edges(g.left) == [[0, 3], [1, 3], [2, 4], [5, 7]]
    assert edges(g.right) == [[3, 0], [4, 2]]


def test_lane_selection_uses_scene_frame_bbox_of_long_lanes() -> None:
    """A long diagonal lane past the corner of the rotated range: its scene bbox overlaps the
    range although its world bbox misses the rotated range's world bbox (needs the margin)."""
    theta = math.pi / 4
    orig = np.array([1000.0, -500.0])
    scene_pts = np.array([[160.0, -50.0], [105.0, -105.0], [50.0, -160.0]])
    world = scene_pts @ np.array([[math.cos(theta), -math.sin(theta)],
                                  [math.sin(theta), math.cos(theta)]]) + orig
    far = scene_pts + [[300.0, 0.0]]  # bbox x ∈ [350, 460]: outside
    world_far = far @ np.array([[math.cos(theta), -math.sin(theta)],
                                [math.sin(theta), math.cos(theta)]]) + orig
    m = CityMap.from_segments(City.PIT, [lane(1, world.tolist()), lane(2, world_far.tolist())])
    g = build_lane_graph(m, orig, theta, CFG)
    assert g.lane_ids.tolist() == [1]
    np.testing.assert_allclose(g.ctrs, (scene_pts[1:] + scene_pts[:-1]) / 2, atol=1e-4)


def test_empty_scene() -> None:
    g = build_lane_graph(tiny_map(), np.array([5000.0, 5000.0]), 1.0, CFG)
    assert g.num_lanes == g.num_nodes == 0
    assert g.ctrs.shape == (0, 2) and g.lane_offsets.tolist() == [0]
    for a in (g.pre_pairs, g.suc_pairs, g.left_pairs, g.right_pairs, g.left, g.right,
              *g.pre, *g.suc):
        assert a.shape == (0, 2) and a.dtype == np.int32


# --- dilation against scipy matrix powers -----------------------------------------------------

def scipy_powers(e: np.ndarray, n: int, num_scales: int) -> list[set[tuple[int, int]]]:
    a = sp.csr_matrix((np.ones(len(e), dtype=np.int64), (e[:, 0], e[:, 1])), shape=(n, n))
    a.data[:] = 1
    out, m = [], a
    for _ in range(num_scales):
        m.data = (m.data > 0).astype(np.int64)
        m.eliminate_zeros()
        coo = m.tocoo()
        out.append(set(zip(coo.row.tolist(), coo.col.tolist(), strict=True)))
        m = m @ m
    return out


@pytest.mark.parametrize("seed", range(12))
def test_dilated_edges_match_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 80))
    e = rng.integers(0, n, size=(int(rng.integers(0, 3 * n)), 2))
    got = dilated_edges(e, n, 6)
    for k, (g, want) in enumerate(zip(got, scipy_powers(e, n, 6), strict=True)):
        assert g.dtype == np.int32
        assert np.all(np.diff(g[:, 0].astype(np.int64) * n + g[:, 1]) > 0), "sorted, unique"
        assert set(map(tuple, g.tolist())) == want, f"scale {k}"


def test_dilated_edges_of_a_large_graph_match_scipy() -> None:
    """More than 2**15 nodes: keys no longer fit int32."""
    rng = np.random.default_rng(7)
    n = 40_000
    e = np.concatenate([rng.integers(0, n, size=(600, 2)),  # chains and a few branches
                        np.stack([np.arange(1, 500), np.arange(0, 499)], axis=1)])
    for k, (g, want) in enumerate(zip(dilated_edges(e, n, 6), scipy_powers(e, n, 6),
                                      strict=True)):
        assert g.dtype == np.int32
        assert set(map(tuple, g.tolist())) == want, f"scale {k}"


def ref_nodes(city_map: CityMap, orig: np.ndarray, theta: float, cfg: PreprocessConfig):
    """Brute force: kept rows, and per node (lane row, centre, segment vector), float64."""
    x_min, x_max, y_min, y_max = cfg.pred_range
    kept, nodes = [], []
    for row, seg in enumerate(city_map.segments):
        c = to_scene(seg.centerline, orig, theta)
        if c[:, 0].min() <= x_max and c[:, 0].max() >= x_min and c[:, 1].min() <= y_max \
                and c[:, 1].max() >= y_min:
            kept.append(row)
            nodes += [(row, (c[k] + c[k + 1]) / 2, c[k + 1] - c[k]) for k in range(len(c) - 1)]
    return kept, nodes


def ref_pre_suc(city_map: CityMap, kept: list[int], nodes: list) -> tuple[set, set]:
    """Scale-1 node edges from the segments' id lists, with Python loops."""
    ids = {city_map.segments[r].id: r for r in kept}
    of_lane: dict[int, list[int]] = {}
    for i, (row, _, _) in enumerate(nodes):
        of_lane.setdefault(row, []).append(i)
    pre, suc = set(), set()
    for row in kept:
        seg, mine = city_map.segments[row], of_lane.get(row, [])
        pre |= {(mine[k + 1], mine[k]) for k in range(len(mine) - 1)}
        suc |= {(mine[k], mine[k + 1]) for k in range(len(mine) - 1)}
        for p in seg.predecessors:
            if p in ids and mine and of_lane.get(ids[p]):
                pre.add((mine[0], of_lane[ids[p]][-1]))
        for s in seg.successors:
            if s in ids and mine and of_lane.get(ids[s]):
                suc.add((mine[-1], of_lane[ids[s]][0]))
    return pre, suc


def scene_params(rng: np.random.Generator, city_map: CityMap) -> tuple[np.ndarray, float]:
    pts = city_map.centerline_points
    return pts[rng.integers(len(pts))] + rng.normal(0, 5, 2), float(rng.uniform(-np.pi, np.pi))


def random_case(seed: int) -> tuple[CityMap, np.ndarray, float, PreprocessConfig]:
    rng = np.random.default_rng(seed)
    m = random_city_map(rng, n_streets=3, block=float(rng.uniform(35, 70)),
                        max_lanes=int(rng.integers(1, 4)), pieces=int(rng.integers(1, 4)),
                        points=(2, 10), drop_ref=0.15 if seed % 2 else 0.0,
                        single_point=0.05 if seed % 3 == 0 else 0.0)
    cfg = replace(CFG, pred_range=(-float(rng.uniform(30, 80)), float(rng.uniform(30, 80)),
                                   -float(rng.uniform(30, 80)), float(rng.uniform(30, 80))))
    orig, theta = scene_params(rng, m)
    return m, orig, theta, cfg


@pytest.mark.parametrize("seed", range(8))
def test_random_maps_nodes_and_edges_match_brute_force(seed: int) -> None:
    m, orig, theta, cfg = random_case(seed)
    g = build_lane_graph(m, orig, theta, cfg)
    kept, nodes = ref_nodes(m, orig, theta, cfg)
    assert g.lane_rows.tolist() == kept
    assert g.lane_ids.tolist() == [m.segments[r].id for r in kept]
    assert [kept[i] for i in g.lane_idcs] == [n[0] for n in nodes]
    np.testing.assert_allclose(g.ctrs, np.array([n[1] for n in nodes]).reshape(-1, 2),
                               atol=1e-4)
    np.testing.assert_allclose(g.feats, np.array([n[2] for n in nodes]).reshape(-1, 2),
                               atol=1e-4)
    pre, suc = ref_pre_suc(m, kept, nodes)
    assert set(map(tuple, g.pre[0].tolist())) == pre
    assert set(map(tuple, g.suc[0].tolist())) == suc
    n = g.num_nodes
    for ours, scale1 in ((g.pre, g.pre[0]), (g.suc, g.suc[0])):
        for k, want in enumerate(scipy_powers(scale1, n, cfg.num_scales)):
            assert set(map(tuple, ours[k].tolist())) == want, f"scale {k}"


def ref_left_right(city_map: CityMap, kept: list[int], nodes: list, cfg: PreprocessConfig,
                   side: str) -> dict[int, tuple[float, list[tuple[float, float, int]]]]:
    """Per node with candidates: the candidate list (distance, heading diff, j)."""
    ids = {city_map.segments[r].id: r for r in kept}
    out = {}
    for i, (row, ci, fi) in enumerate(nodes):
        seg = city_map.segments[row]
        nb = seg.l_neighbor_id if side == "left" else seg.r_neighbor_id
        if nb not in ids:
            continue
        b = city_map.segments[ids[nb]]
        lanes = {ids[nb]} | {ids[x] for x in (*b.predecessors, *b.successors) if x in ids}
        cands = []
        for j, (rj, cj, fj) in enumerate(nodes):
            if rj in lanes:
                dt = abs(math.atan2(fi[1], fi[0]) - math.atan2(fj[1], fj[0]))
                cands.append((math.hypot(*(ci - cj)), min(dt, 2 * math.pi - dt), j))
        if cands:
            out[i] = cands
    return out


@pytest.mark.parametrize("seed", range(8))
def test_random_maps_left_right_match_brute_force(seed: int) -> None:
    m, orig, theta, cfg = random_case(100 + seed)
    g = build_lane_graph(m, orig, theta, cfg)
    kept, nodes = ref_nodes(m, orig, theta, cfg)
    tol = 1e-6
    checked = 0
    for side, got_edges in (("left", g.left), ("right", g.right)):
        got = dict(map(tuple, got_edges.tolist()))
        assert len(got) == len(got_edges), "at most one edge per node"
        ref = ref_left_right(m, kept, nodes, cfg, side)
        assert set(got) <= set(ref)
        for i, cands in ref.items():
            d_min = min(c[0] for c in cands)
            nearest = [c for c in cands if c[0] <= d_min + tol]  # near-ties accepted
            exact = min(cands)  # the rule: nearest, ties → lowest j
            want = exact[2] if exact[0] < cfg.cross_dist and exact[1] < cfg.cross_angle else None
            if got.get(i) == want:
                checked += want is not None
                continue
            if i in got:  # a near-tie pick, which must itself pass the thresholds
                d, dt, _ = next(c for c in nearest if c[2] == got[i])
                assert d < cfg.cross_dist + tol and dt < cfg.cross_angle + tol
            else:  # dropped: a near-tie candidate or the threshold itself is ambiguous
                assert any(c[0] >= cfg.cross_dist - tol or c[1] >= cfg.cross_angle - tol
                           for c in nearest)
    assert checked > 0


# --- invariance under a rigid motion of the world ---------------------------------------------

def moved_map(city_map: CityMap, rot: np.ndarray, shift: np.ndarray) -> CityMap:
    segs = [LaneSegment(**{**s.__dict__, "centerline": s.centerline @ rot.T + shift})
            for s in city_map.segments]
    return CityMap.from_segments(city_map.city, segs)


@pytest.mark.parametrize("seed", range(4))
def test_outputs_invariant_under_world_rotation_and_translation(seed: int) -> None:
    rng = np.random.default_rng(200 + seed)
    m = random_city_map(rng, n_streets=3, block=50.0, pieces=2, points=(3, 10))
    seq = random_sequence(rng, m, n_tracks=20, spread=80.0)
    phi = rng.uniform(-np.pi, np.pi)
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    shift = rng.uniform(-5000, 5000, 2)
    seq2 = replace(seq, xy=seq.xy @ rot.T + shift)
    a = preprocess_scene(seq, m, CFG, True)
    b = preprocess_scene(seq2, moved_map(m, rot, shift), CFG, True)
    np.testing.assert_allclose(b.orig, a.orig @ rot.T + shift, atol=1e-6)
    assert math.isclose(math.remainder(b.theta - (a.theta - phi), 2 * math.pi), 0, abs_tol=1e-9)
    assert a.graph.num_nodes > 50 and len(a.graph.left) > 0
    for part in ("actors", "graph"):
        x, y = getattr(a, part), getattr(b, part)
        for name, u in x.__dict__.items():
            v = getattr(y, name)
            if name in ("orig", "theta"):
                continue
            for uu, vv in (zip(u, v, strict=True) if isinstance(u, tuple) else [(u, v)]):
                assert uu.dtype == vv.dtype and uu.shape == vv.shape, name
                if uu.dtype.kind == "f":
                    np.testing.assert_allclose(uu, vv, atol=1e-4, err_msg=name)
                else:
                    np.testing.assert_array_equal(uu, vv, err_msg=name)
    np.testing.assert_array_equal(a.d2i, b.d2i)


def test_record_fields() -> None:
    seq = make_sequence([("a", ObjectType.AGENT, np.arange(50),
                          np.stack([np.arange(50) - 19.0, np.zeros(50)], axis=1))])
    r = preprocess_scene(seq, tiny_map(), CFG, True)
    assert r.seq_id == 1 and r.city is City.MIA
    assert r.orig.dtype == np.float64 and r.orig.tolist() == [0.0, 0.0] and r.theta == 0.0
    assert r.graph.num_nodes == 14 and r.d2i.dtype == np.int16


def test_left_right_ties_go_to_the_lowest_node_index() -> None:
    m = CityMap.from_segments(City.MIA, [
        lane(1, [(-1, 0), (1, 0)], left=2, right=3),
        lane(2, [(-4, 3), (0, 3), (4, 3)]),  # nodes (−2, 3), (2, 3): both √13 from (0, 0)
        lane(3, [(4, -3), (0, -3), (-4, -3)]),  # opposite direction: equally near, 180° off
    ])
    g = build_lane_graph(m, np.zeros(2), 0.0, CFG)
    assert edges(g.left) == [[0, 1]]
    assert edges(g.right) == []


# --- many scenes at once ----------------------------------------------------------------------

@pytest.mark.parametrize("with_future", [True, False])
def test_batched_scenes_equal_scene_by_scene(with_future: bool) -> None:
    """preprocess_scenes on scenes of two maps, interleaved, with and without MapQuery, plus a
    scene with no lanes and one with the same map object twice: every array equals
    preprocess_scene's, byte for byte (no index leaks across the scenes of a batch)."""
    rng = np.random.default_rng(11)
    maps = [random_city_map(rng, n_streets=4, block=45.0, max_lanes=3, pieces=3,
                            points=(2, 9), drop_ref=0.15, single_point=0.05),
            CityMap.from_segments(City.PIT, random_city_map(
                rng, n_streets=3, block=60.0, max_lanes=2, pieces=2, points=(3, 8)).segments)]
    seqs, on = [], []
    for i in range(37):
        m = maps[int(rng.random() < 0.4)]
        seq = random_sequence(rng, m, n_tracks=12, seq_id=i, spread=60.0)
        if i == 17:  # far from every lane
            seq = replace(seq, xy=seq.xy + 1e5)
        seqs.append(seq)
        on.append(m)
    queries = {id(m): MapQuery.of(m) for m in maps}
    cfg = replace(CFG, pred_range=(-40.0, 60.0, -50.0, 45.0))
    want = [record_arrays(preprocess_scene(s, m, cfg, with_future))
            for s, m in zip(seqs, on, strict=True)]
    assert sum(len(w["left"]) for w in want) > 0 and len(want[17]["lane_ids"]) == 0
    for city_maps in (on, [queries[id(m)] for m in on]):
        got = preprocess_scenes(seqs, city_maps, cfg, with_future)
        for rec, w, seq in zip(got, want, seqs, strict=True):
            assert rec.seq_id == seq.seq_id
            for name, arr in record_arrays(rec).items():
                if w[name] is None:
                    assert arr is None, name
                    continue
                assert arr.dtype == w[name].dtype and arr.shape == w[name].shape, name
                assert arr.tobytes() == w[name].tobytes(), name
