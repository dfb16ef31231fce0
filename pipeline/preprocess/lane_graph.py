"""One scene's lane graph (docs/format.md#lane-graph): lanes, segment nodes, pre/suc, left/right."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..arrays import concat_ranges, exclusive_cumsum, sorted_unique
from ..types import CityMap, TurnDirection
from .config import PreprocessConfig
from .scene import to_scene, to_world

_EMPTY_EDGES = np.zeros((0, 2), dtype=np.int32)


@dataclass(frozen=True)
class LaneGraph:
    """Lane nodes and edges of one scene, in the scene frame.

    L lanes (ascending map table rows), N nodes (centerline segments, lane by lane). Edge arrays
    are (E, 2) int32 rows (u, v) = "u receives from v", sorted by (u, v). Lane pair arrays are
    (P, 2) int32 rows [i, j] = "lane j is lane i's predecessor / successor / left / right",
    ordered by i, then as the map lists them. `pre[k]` / `suc[k]` hold walks of exactly 2**k steps.
    `left` / `right`: node i of lane a → the nearest node j (ties: lowest j) of the lanes {b} ∪
    pre(b) ∪ suc(b), b = a's left / right neighbour (kept lanes only), kept if closer than
    cross_dist with a wrapped segment-heading difference below cross_angle.
    """

    lane_rows: np.ndarray  # (L,) int32 map table rows, ascending
    lane_ids: np.ndarray  # (L,) int64 map lane ids
    lane_offsets: np.ndarray  # (L + 1,) int32: lane i's nodes are lane_offsets[i]:lane_offsets[i+1]
    ctrs: np.ndarray  # (N, 2) float32 segment midpoints
    feats: np.ndarray  # (N, 2) float32 segment vectors p_{k+1} − p_k
    turn: np.ndarray  # (N, 2) bool [turns left, turns right]
    control: np.ndarray  # (N,) bool has_traffic_control
    intersect: np.ndarray  # (N,) bool is_intersection
    lane_idcs: np.ndarray  # (N,) int32 lane index of each node
    pre_pairs: np.ndarray  # (P, 2) int32
    suc_pairs: np.ndarray  # (P, 2) int32
    left_pairs: np.ndarray  # (P, 2) int32
    right_pairs: np.ndarray  # (P, 2) int32
    pre: tuple[np.ndarray, ...]  # num_scales × (E, 2) int32
    suc: tuple[np.ndarray, ...]  # num_scales × (E, 2) int32
    left: np.ndarray  # (E, 2) int32, at most one row per u
    right: np.ndarray  # (E, 2) int32, at most one row per u

    @property
    def num_nodes(self) -> int:
        return int(self.ctrs.shape[0])

    @property
    def num_lanes(self) -> int:
        return int(self.lane_rows.shape[0])


# --- lane query -------------------------------------------------------------------------------

def _lanes_in_range(city_map: CityMap, orig: np.ndarray, theta: float,
                    cfg: PreprocessConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows (ascending) of lanes whose scene-frame centerline bbox overlaps pred_range, their
    concatenated scene-frame centerline points (float64) and point counts."""
    x_min, x_max, y_min, y_max = cfg.pred_range
    corners = to_world(np.array([[x_min, y_min], [x_min, y_max], [x_max, y_min], [x_max, y_max]]),
                       orig, theta)
    # If a lane's scene-frame centerline bbox meets pred_range at q, every centerline point lies
    # within that bbox's diagonal of q, at most the table bbox's width + height: so the lane's
    # table bbox meets the world bbox of pred_range grown by the map's largest such extent.
    lo = corners.min(axis=0) - city_map.max_lane_extent
    hi = corners.max(axis=0) + city_map.max_lane_extent
    rows = city_map.rows_in_box(lo[0], lo[1], hi[0], hi[1])
    offsets = city_map.centerline_offsets
    starts = offsets[rows]
    lens = offsets[rows + 1] - starts
    pts = to_scene(np.take(city_map.centerline_points, concat_ranges(starts, lens), axis=0),
                   orig, theta)
    first = exclusive_cumsum(lens)
    p_lo = np.minimum.reduceat(pts, first, axis=0)
    p_hi = np.maximum.reduceat(pts, first, axis=0)
    keep = ((p_lo[:, 0] <= x_max) & (p_hi[:, 0] >= x_min)
            & (p_lo[:, 1] <= y_max) & (p_hi[:, 1] >= y_min))
    return rows[keep], pts[np.repeat(keep, lens)], lens[keep]


def _nodes(pts: np.ndarray, lens: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Segment nodes of concatenated centerlines: lane offsets (L + 1,) int64, centres and
    segment vectors (N, 2) float64, lane index (N,) int32."""
    nn = np.maximum(lens - 1, 0)
    lane_offsets = np.zeros(lens.size + 1, dtype=np.int64)
    np.cumsum(nn, out=lane_offsets[1:])
    is_node = np.ones(pts.shape[0], dtype=bool)
    is_node[np.cumsum(lens) - 1] = False  # a lane's last point starts no segment
    k = np.flatnonzero(is_node)
    p0, p1 = np.take(pts, k, axis=0), np.take(pts, k + 1, axis=0)
    lane_idcs = np.repeat(np.arange(lens.size, dtype=np.int32), nn)
    return lane_offsets, (p0 + p1) / 2, p1 - p0, lane_idcs


def _lane_pairs(city_map: CityMap, rows: np.ndarray) -> list[np.ndarray]:
    """pre, suc, left, right lane pairs [i, j] among the kept rows (one searchsorted for all)."""
    n = rows.size
    if n == 0:
        return [_EMPTY_EDGES] * 4
    lanes = np.arange(n, dtype=np.int64)
    nbrs, srcs = [], []
    for offsets, targets in ((city_map.pre_offsets, city_map.pre_rows),
                             (city_map.suc_offsets, city_map.suc_rows)):
        counts = offsets[rows + 1] - offsets[rows]
        nbrs.append(np.take(targets, concat_ranges(offsets[rows], counts)))
        srcs.append(np.repeat(lanes, counts))
    nbrs += [np.take(city_map.left, rows), np.take(city_map.right, rows)]
    srcs += [lanes, lanes]
    nbr = np.concatenate(nbrs)
    loc = np.minimum(np.searchsorted(rows, nbr), n - 1)
    found = np.take(rows, loc) == nbr  # -1 (no neighbour) never matches
    pairs = np.stack([np.concatenate(srcs), loc], axis=1).astype(np.int32)
    cuts = np.cumsum([a.size for a in nbrs])[:-1]
    return [p[f] for p, f in zip(np.split(pairs, cuts), np.split(found, cuts), strict=True)]


# --- dilation ---------------------------------------------------------------------------------

def _square(keys: np.ndarray, n: int) -> np.ndarray:
    """Boolean square of an n × n matrix given as sorted unique keys u * n + v (CSR order)."""
    u, v = np.divmod(keys, n)
    deg = np.bincount(u, minlength=n)
    row_start = np.cumsum(deg) - deg
    counts = np.take(deg, v)
    walk = concat_ranges(np.take(row_start, v), counts)  # entries of row v, for each (u, v)
    return sorted_unique(np.repeat(u * n, counts) + np.take(v, walk))


def _key_powers(keys: np.ndarray, n: int, num_scales: int) -> list[np.ndarray]:
    """[A, A², A⁴, …] as sorted keys, for sorted unique keys of A."""
    out = [keys]
    for _ in range(1, num_scales):
        keys = _square(keys, n) if keys.size else keys
        out.append(keys)
    return out


def _edges(keys: np.ndarray, n: int) -> np.ndarray:
    """(E, 2) int32 rows (u, v) of keys u * n + v."""
    e = np.empty((keys.size, 2), dtype=np.int32)
    np.divmod(keys, n, out=(e[:, 0], e[:, 1]), casting="unsafe")
    return e


def _transposed(e: np.ndarray, n: int) -> np.ndarray:
    """Rows (v, u) of the (u, v) edges, sorted."""
    keys = e[:, 1] * np.int64(n)
    keys += e[:, 0]
    keys.sort()
    return _edges(keys, n)


def dilated_edges(edges: np.ndarray, num_nodes: int, num_scales: int) -> tuple[np.ndarray, ...]:
    """Edge lists of A, A², A⁴, …, A^(2^(num_scales−1)) for the boolean adjacency A[u, v] of
    (E, 2) rows (u, v): walks of exactly 2**k steps, each (E_k, 2) int32 sorted by (u, v)."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    keys = sorted_unique(e[:, 0] * num_nodes + e[:, 1])
    return tuple(_edges(k, num_nodes) for k in _key_powers(keys, num_nodes, num_scales))


def _pre_suc(lane_offsets: np.ndarray, lane_idcs: np.ndarray, pre_pairs: np.ndarray,
             suc_pairs: np.ndarray, num_scales: int
             ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Dilated node-level pre and suc edges from the within-lane chains and lane pairs."""
    n = int(lane_idcs.size)
    first, last = lane_offsets[:-1].astype(np.int64), lane_offsets[1:].astype(np.int64) - 1
    has_nodes = first <= last
    pre_pairs = pre_pairs[has_nodes[pre_pairs[:, 0]] & has_nodes[pre_pairs[:, 1]]]
    suc_pairs = suc_pairs[has_nodes[suc_pairs[:, 0]] & has_nodes[suc_pairs[:, 1]]]
    within = np.flatnonzero(lane_idcs[1:] == lane_idcs[:-1])  # node k with k + 1 in its lane
    pre = sorted_unique(np.concatenate([(within + 1) * n + within,
                                        first[pre_pairs[:, 0]] * n + last[pre_pairs[:, 1]]]))
    suc = sorted_unique(np.concatenate([within * n + within + 1,
                                        last[suc_pairs[:, 0]] * n + first[suc_pairs[:, 1]]]))
    pre_e = tuple(_edges(k, n) for k in _key_powers(pre, n, num_scales))
    suc_1 = _transposed(pre_e[0], n)
    if np.array_equal(suc_1, _edges(suc, n)):  # suc = preᵀ, hence suc^k = (pre^k)ᵀ
        return pre_e, (suc_1, *(_transposed(e, n) for e in pre_e[1:]))
    return pre_e, tuple(_edges(k, n) for k in _key_powers(suc, n, num_scales))


# --- left / right -----------------------------------------------------------------------------

def _left_right(lane_offsets: np.ndarray, pre_pairs: np.ndarray, suc_pairs: np.ndarray,
                left_pairs: np.ndarray, right_pairs: np.ndarray, ctrs: np.ndarray,
                feats: np.ndarray, cfg: PreprocessConfig) -> tuple[np.ndarray, np.ndarray]:
    """Node-level left/right edges (docs/format.md#left-and-right-edges), both sides in one pass.

    For node i of lane a and side s, the candidate lanes are b = a's s-neighbour and b's
    predecessors and successors (kept lanes only); the candidate nodes are their nodes. The
    nearest candidate by centre distance (ties: lowest node index) becomes (u = i, v = j) if the
    distance is < cross_dist and the wrapped heading difference of the segments is < cross_angle.
    """
    num_lanes = lane_offsets.size - 1
    first = lane_offsets[:-1].astype(np.int64)
    nn = np.diff(lane_offsets).astype(np.int64)

    # lane level: (side * L + a) * L + c for every candidate lane c
    nbr = np.concatenate([pre_pairs, suc_pairs]).astype(np.int64)
    order = np.argsort(nbr[:, 0], kind="stable")
    nbr_c = np.take(nbr[:, 1], order)
    nbr_off = np.searchsorted(np.take(nbr[:, 0], order), np.arange(num_lanes + 1))
    base = np.concatenate([left_pairs, right_pairs]).astype(np.int64)
    group = base[:, 0] + np.repeat([0, num_lanes], [left_pairs.shape[0], right_pairs.shape[0]])
    b = base[:, 1]
    counts = np.take(nbr_off, b + 1) - np.take(nbr_off, b)
    cand = np.concatenate([group * num_lanes + b,
                           np.repeat(group * num_lanes, counts)
                           + np.take(nbr_c, concat_ranges(np.take(nbr_off, b), counts))])
    group, c = np.divmod(sorted_unique(cand), num_lanes)
    c_nodes = np.take(nn, c)
    group, c, c_nodes = group[c_nodes > 0], c[c_nodes > 0], c_nodes[c_nodes > 0]
    if group.size == 0:
        return _EMPTY_EDGES, _EMPTY_EDGES

    # per (side, a) group: candidate node list = concatenated node ranges of its lanes c
    cand_nodes = concat_ranges(np.take(first, c), c_nodes)
    new_group = np.empty(group.size, dtype=bool)
    new_group[0] = True
    np.not_equal(group[1:], group[:-1], out=new_group[1:])
    g_start = np.flatnonzero(new_group)
    g_id = group[g_start]
    g_m = np.add.reduceat(c_nodes, g_start)
    g_off = exclusive_cumsum(c_nodes)[g_start]
    g_side, g_lane = np.divmod(g_id, num_lanes)
    g_rows = np.take(nn, g_lane)

    # one row per (side, node i); row r's pairs are i × its group's candidate nodes
    row_g = np.repeat(np.arange(g_id.size), g_rows)
    row_i = concat_ranges(np.take(first, g_lane), g_rows)
    row_m = np.take(g_m, row_g)
    j = np.take(cand_nodes, concat_ranges(np.take(g_off, row_g), row_m))
    z = ctrs[:, 0] + 1j * ctrs[:, 1]
    d = np.repeat(np.take(z, row_i), row_m) - np.take(z, j)
    d2 = d.real * d.real + d.imag * d.imag
    row_start = exclusive_cumsum(row_m)
    best = np.minimum.reduceat(d2, row_start)
    at_min = np.flatnonzero(d2 == np.repeat(best, row_m))
    row_of = np.searchsorted(row_start, at_min, side="right") - 1
    first_min = np.empty(at_min.size, dtype=bool)
    first_min[0] = True
    np.not_equal(row_of[1:], row_of[:-1], out=first_min[1:])
    row_j = np.take(j, at_min[first_min])

    heading = np.arctan2(feats[:, 1], feats[:, 0])
    dt = np.abs(np.take(heading, row_i) - np.take(heading, row_j))
    dt = np.where(dt > np.pi, 2 * np.pi - dt, dt)
    ok = (best < cfg.cross_dist ** 2) & (dt < cfg.cross_angle)
    edges = np.stack([row_i, row_j], axis=1).astype(np.int32)
    row_side = np.take(g_side, row_g)
    return edges[ok & (row_side == 0)], edges[ok & (row_side == 1)]


# --- graph ------------------------------------------------------------------------------------

def build_lane_graph(city_map: CityMap, orig: np.ndarray, theta: float,
                     cfg: PreprocessConfig) -> LaneGraph:
    """Lane graph of the scene with frame (orig, θ): docs/format.md#lane-graph.

    Lanes are every lane whose scene-frame centerline bbox overlaps `cfg.pred_range`, kept whole,
    in ascending table-row order. Lanes whose centerline has a single point have no nodes (and
    no node-level edges) but keep their lane pairs. Centerlines must not be empty.
    """
    rows, pts, lens = _lanes_in_range(city_map, np.asarray(orig, dtype=np.float64), theta, cfg)

    lane_offsets, ctrs, feats, lane_idcs = _nodes(pts, lens)
    pre_pairs, suc_pairs, left_pairs, right_pairs = _lane_pairs(city_map, rows)
    pre, suc = _pre_suc(lane_offsets, lane_idcs, pre_pairs, suc_pairs, cfg.num_scales)
    left, right = _left_right(lane_offsets, pre_pairs, suc_pairs, left_pairs, right_pairs,
                              ctrs, feats, cfg)

    turn = np.take(np.take(city_map.turn, rows), lane_idcs)
    return LaneGraph(
        lane_rows=rows.astype(np.int32),
        lane_ids=np.take(city_map.lane_ids, rows),
        lane_offsets=lane_offsets.astype(np.int32),
        ctrs=ctrs.astype(np.float32),
        feats=feats.astype(np.float32),
        turn=turn[:, None] == np.array([TurnDirection.LEFT, TurnDirection.RIGHT], dtype=np.int8),
        control=np.take(np.take(city_map.has_traffic_control, rows), lane_idcs),
        intersect=np.take(np.take(city_map.is_intersection, rows), lane_idcs),
        lane_idcs=lane_idcs,
        pre_pairs=pre_pairs, suc_pairs=suc_pairs, left_pairs=left_pairs, right_pairs=right_pairs,
        pre=pre, suc=suc, left=left, right=right,
    )
