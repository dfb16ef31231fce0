"""Lane graphs (docs/format.md#lane-graph): lanes, segment nodes, pre/suc, left/right.

`build_lane_graphs` computes the graphs of many scenes of one map in one pass of numpy calls
(global lane / node indices, scenes never linked), which is what the stage runs;
`build_lane_graph` is the same for one scene.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from ..arrays import concat_ranges, exclusive_cumsum, run_starts, sorted_unique
from ..types import CityMap, TurnDirection
from .config import PreprocessConfig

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

def _complex(points: np.ndarray) -> np.ndarray:
    """(..., 2) float64 → (...,) complex128, exactly (a view when possible)."""
    return np.ascontiguousarray(points, dtype=np.float64).view(np.complex128)[..., 0]


@dataclass(frozen=True)
class MapQuery:
    """A city map with the per-lane arrays the batched lane query reuses across scenes: build one
    per map (`MapQuery.of`, ~1 ms for an Argoverse city) and pass it wherever a map goes."""

    city_map: CityMap
    table_box: np.ndarray  # (4, L) float64: table bbox x_min, y_min, x_max, y_max, contiguous
    line_box: np.ndarray  # (4, L) float64: the same of the world-frame centerline points

    @classmethod
    def of(cls, city_map: CityMap) -> MapQuery:
        off = city_map.centerline_offsets
        pts = city_map.centerline_points
        line_box = np.full((4, city_map.num_lanes), np.nan)  # empty centerline: never kept
        rows = np.flatnonzero(off[1:] > off[:-1])
        if rows.size:
            x, y = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
            at = off[rows]
            line_box[:, rows] = [np.minimum.reduceat(x, at), np.minimum.reduceat(y, at),
                                 np.maximum.reduceat(x, at), np.maximum.reduceat(y, at)]
        return cls(city_map, np.ascontiguousarray(city_map.halluc_bbox.T), line_box)


def _lanes_in_range(city_map: CityMap, origs: np.ndarray, thetas: np.ndarray,
                    cfg: PreprocessConfig, query: MapQuery | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lanes of S scenes (frames `origs` (S, 2), `thetas` (S,)) whose scene-frame centerline bbox
    overlaps pred_range: their scene (ascending), map row (ascending per scene), concatenated
    scene-frame centerline points (float64) and point counts. `query`: `city_map`'s, if built."""
    x_min, x_max, y_min, y_max = cfg.pred_range
    box = _complex(np.array([[x_min, y_min], [x_min, y_max], [x_max, y_min], [x_max, y_max]]))
    o = _complex(origs)
    rot = np.empty(o.shape, dtype=np.complex128)
    rot.real, rot.imag = np.cos(thetas), np.sin(thetas)
    corners = (box[None, :] * np.conj(rot)[:, None] + o[:, None])[..., None].view(np.float64)
    # If a lane's scene-frame centerline bbox meets pred_range at q, every centerline point lies
    # within that bbox's diagonal of q, at most the table bbox's width + height: so the lane's
    # table bbox meets the world bbox of pred_range grown by the map's largest such extent.
    lo = corners.min(axis=1) - city_map.max_lane_extent
    hi = corners.max(axis=1) + city_map.max_lane_extent
    b = city_map.halluc_bbox.T if query is None else query.table_box
    hit = b[0] <= hi[:, :1]
    hit &= b[2] >= lo[:, :1]
    hit &= b[1] <= hi[:, 1:]
    hit &= b[3] >= lo[:, 1:]
    scene, rows = np.divmod(np.flatnonzero(hit), b.shape[1])
    if query is not None and rows.size:
        # The scene-frame bbox of a lane's points lies within that of its world bbox's corners
        # (x and y are linear in the point): a lane whose corner bbox misses pred_range by more
        # than rounding can be dropped before its points are transformed.
        c = np.take(query.line_box, rows, axis=1)
        z = np.empty((4, rows.size), dtype=np.complex128)
        z.real, z.imag = c[[0, 0, 2, 2]], c[[1, 3, 1, 3]]
        z -= np.take(o, scene)
        z *= np.take(rot, scene)
        eps = 1e-6 + 1e-12 * float(np.abs(corners).max())
        zr, zi = z.real, z.imag
        near = ((zr.min(axis=0) <= x_max + eps) & (zr.max(axis=0) >= x_min - eps)
                & (zi.min(axis=0) <= y_max + eps) & (zi.max(axis=0) >= y_min - eps))
        scene, rows = scene[near], rows[near]
    offsets = city_map.centerline_offsets
    starts = offsets[rows]
    lens = offsets[rows + 1] - starts
    at = np.repeat(scene, lens)
    z = _complex(np.take(city_map.centerline_points, concat_ranges(starts, lens), axis=0))
    pts = ((z - np.take(o, at)) * np.take(rot, at))[:, None].view(np.float64)
    if rows.size == 0:
        return scene, rows, pts, lens
    first = exclusive_cumsum(lens)
    p_lo = np.minimum.reduceat(pts, first, axis=0)
    p_hi = np.maximum.reduceat(pts, first, axis=0)
    keep = ((p_lo[:, 0] <= x_max) & (p_hi[:, 0] >= x_min)
            & (p_lo[:, 1] <= y_max) & (p_hi[:, 1] >= y_min))
    return scene[keep], rows[keep], pts[np.repeat(keep, lens)], lens[keep]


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


def _lane_pairs(city_map: CityMap, rows: np.ndarray, scene: np.ndarray) -> list[np.ndarray]:
    """pre, suc, left, right lane pairs [i, j] among the kept lanes, i and j of the same scene
    (lanes sorted by (scene, row); one searchsorted for all)."""
    n = rows.size
    if n == 0:
        return [_EMPTY_EDGES] * 4
    lanes = np.arange(n, dtype=np.int64)
    key = scene * np.int64(city_map.num_lanes) + rows  # ascending
    base = key - rows
    nbrs, srcs = [], []
    for offsets, targets in ((city_map.pre_offsets, city_map.pre_rows),
                             (city_map.suc_offsets, city_map.suc_rows)):
        counts = offsets[rows + 1] - offsets[rows]
        nbr = np.take(targets, concat_ranges(offsets[rows], counts))
        nbrs.append(np.repeat(base, counts) + nbr)
        srcs.append(np.repeat(lanes, counts))
    side = [np.take(city_map.left, rows), np.take(city_map.right, rows)]
    nbrs += [base + side[0], base + side[1]]
    srcs += [lanes, lanes]
    nbr = np.concatenate(nbrs)
    loc = np.minimum(np.searchsorted(key, nbr), n - 1)
    found = np.take(key, loc) == nbr
    found[nbr.size - 2 * n:] &= np.concatenate(side) >= 0  # -1: no neighbour
    pairs = np.stack([np.concatenate(srcs), loc], axis=1).astype(np.int32)
    cuts = np.cumsum([a.size for a in nbrs])[:-1]
    return [p[f] for p, f in zip(np.split(pairs, cuts), np.split(found, cuts), strict=True)]


# --- dilation ---------------------------------------------------------------------------------
# An n-node adjacency is a sorted array of unique keys (u << k) | v, k = bits of n − 1: CSR order,
# split by shifts (no division), int32 whenever 2k ≤ 31 (numpy sorts int32 twice as fast).

def _key_bits(n: int) -> tuple[int, type]:
    k = max(1, (n - 1).bit_length())
    return k, (np.int32 if 2 * k <= 31 else np.int64)


def _strictly_sorted_unique(keys: np.ndarray) -> np.ndarray:
    """`sorted_unique`, skipping the sort when `keys` is already strictly increasing."""
    if keys.size < 2 or bool((keys[1:] > keys[:-1]).all()):
        return keys
    return sorted_unique(keys)


def _square(keys: np.ndarray, k: int, n: int) -> np.ndarray:
    """Boolean square of an n × n adjacency given as keys (see above)."""
    u, v = keys >> k, keys & ((1 << k) - 1)
    deg = np.bincount(u, minlength=n)
    counts = np.take(deg, v)
    walk = concat_ranges(np.take(exclusive_cumsum(deg), v), counts)  # row v for each (u, v)
    return _strictly_sorted_unique(np.repeat(u << k, counts) + np.take(v, walk))


def _key_powers(keys: np.ndarray, k: int, n: int, num_scales: int) -> list[np.ndarray]:
    """[A, A², A⁴, …] as sorted keys, for sorted unique keys of A."""
    out = [keys]
    for _ in range(1, num_scales):
        keys = _square(keys, k, n) if keys.size else keys
        out.append(keys)
    return out


_LITTLE = sys.byteorder == "little"


def _pair_shift(base: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per row, base[s] in both 32-bit halves of an int64 (block s has counts[s] rows): subtracted
    from an int32 pair (u, v) viewed as one int64 it subtracts base[s] from u and from v (no
    borrow while u, v >= base[s]; either byte order)."""
    return np.repeat(base[:-1].astype(np.int64) * 0x1_0000_0001, counts)


def _edges(keys: np.ndarray, k: int, base: np.ndarray | None = None,
           bounds: np.ndarray | None = None) -> np.ndarray:
    """(E, 2) int32 rows (u, v) of keys (u << k) | v, less `base[s]` on rows bounds[s]:bounds[s+1]
    when given (global → scene-local node indices)."""
    if not _LITTLE:
        u, v = (keys >> k).astype(np.int64), (keys & ((1 << k) - 1)).astype(np.int64)
        if base is not None and bounds is not None:
            shift = np.repeat(base[:-1].astype(np.int64), np.diff(bounds))
            u, v = u - shift, v - shift
        return np.stack([u, v], axis=1).astype(np.int32)
    # one int64 per row, v in the high half and u in the low half: the int32 pairs (u, v)
    row = (keys & ((1 << k) - 1)).astype(np.int64)
    row <<= 32
    row |= keys >> k
    if base is not None and bounds is not None and base[:-1].any():  # (u, v) >= base: no borrow
        row -= _pair_shift(base, np.diff(bounds))
    return row.view(np.int32).reshape(-1, 2)


def _transposed(keys: np.ndarray, k: int) -> np.ndarray:
    """Sorted keys of the transposed adjacency."""
    t = (keys & ((1 << k) - 1)) << k
    t |= keys >> k
    t.sort()
    return t


def dilated_edges(edges: np.ndarray, num_nodes: int, num_scales: int) -> tuple[np.ndarray, ...]:
    """Edge lists of A, A², A⁴, …, A^(2^(num_scales−1)) for the boolean adjacency A[u, v] of
    (E, 2) rows (u, v): walks of exactly 2**k steps, each (E_k, 2) int32 sorted by (u, v)."""
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    k, dtype = _key_bits(num_nodes)
    keys = sorted_unique(((e[:, 0] << k) | e[:, 1]).astype(dtype))
    return tuple(_edges(x, k) for x in _key_powers(keys, k, num_nodes, num_scales))


def _pre_suc_keys(lane_offsets: np.ndarray, lane_idcs: np.ndarray, pre_pairs: np.ndarray,
                  suc_pairs: np.ndarray, num_scales: int
                  ) -> tuple[int, list[np.ndarray], list[np.ndarray]]:
    """Dilated node-level pre and suc adjacencies (key bits k, pre keys, suc keys per scale)
    from the within-lane chains and lane pairs."""
    n = int(lane_idcs.size)
    k, dtype = _key_bits(n)
    first, last = lane_offsets[:-1].astype(np.int64), lane_offsets[1:].astype(np.int64) - 1
    has_nodes = first <= last
    pre_pairs = pre_pairs[has_nodes[pre_pairs[:, 0]] & has_nodes[pre_pairs[:, 1]]]
    suc_pairs = suc_pairs[has_nodes[suc_pairs[:, 0]] & has_nodes[suc_pairs[:, 1]]]
    within = np.flatnonzero(lane_idcs[1:] == lane_idcs[:-1])  # node k with k + 1 in its lane
    pre = sorted_unique(np.concatenate([((within + 1) << k) | within,
                                        (first[pre_pairs[:, 0]] << k) | last[pre_pairs[:, 1]]]
                                       ).astype(dtype))
    suc = sorted_unique(np.concatenate([(within << k) | (within + 1),
                                        (last[suc_pairs[:, 0]] << k) | first[suc_pairs[:, 1]]]
                                       ).astype(dtype))
    pre_k = _key_powers(pre, k, n, num_scales)
    suc_1 = _transposed(pre, k)
    if np.array_equal(suc_1, suc):  # suc = preᵀ, hence suc^k = (pre^k)ᵀ
        return k, pre_k, [suc_1, *(_transposed(x, k) for x in pre_k[1:])]
    return k, pre_k, _key_powers(suc, k, n, num_scales)


def _pre_suc(lane_offsets: np.ndarray, lane_idcs: np.ndarray, pre_pairs: np.ndarray,
             suc_pairs: np.ndarray, num_scales: int
             ) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Dilated node-level pre and suc edges (E, 2) from the within-lane chains and lane pairs."""
    k, pre, suc = _pre_suc_keys(lane_offsets, lane_idcs, pre_pairs, suc_pairs, num_scales)
    return tuple(_edges(x, k) for x in pre), tuple(_edges(x, k) for x in suc)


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

    # per (side, a) group: its candidate lanes c[g_start[g]:g_start[g] + g_nc[g]]
    g_start = np.flatnonzero(run_starts(group))
    g_nc = np.diff(np.append(g_start, group.size))
    g_side, g_lane = np.divmod(group[g_start], num_lanes)
    g_rows = np.take(nn, g_lane)

    # one row per (side, node i); row r's candidates are its group's lanes, then their nodes
    row_g = np.repeat(np.arange(g_start.size), g_rows)
    row_i = concat_ranges(np.take(first, g_lane), g_rows)
    row_nc = np.take(g_nc, row_g)
    pair_r = np.repeat(np.arange(row_i.size), row_nc)
    pair_c = np.take(c, concat_ranges(np.take(g_start, row_g), row_nc))

    # Drop (i, c) when lane c's node-centre bbox is >= cross_dist from i: its nodes are all at
    # least that far (the bbox gap is a lower bound of every coordinate difference, also after
    # rounding), so the nearest candidate, if it is near enough for an edge, is not in c.
    x, y = np.ascontiguousarray(ctrs[:, 0]), np.ascontiguousarray(ctrs[:, 1])
    starts = first[nn > 0]
    box = np.full((4, num_lanes), np.nan)
    box[:, nn > 0] = [np.minimum.reduceat(x, starts), np.maximum.reduceat(x, starts),
                      np.minimum.reduceat(y, starts), np.maximum.reduceat(y, starts)]
    xi, yi = np.repeat(np.take(x, row_i), row_nc), np.repeat(np.take(y, row_i), row_nc)
    dx = np.maximum(np.maximum(np.take(box[0], pair_c) - xi, xi - np.take(box[1], pair_c)), 0.0)
    dy = np.maximum(np.maximum(np.take(box[2], pair_c) - yi, yi - np.take(box[3], pair_c)), 0.0)
    near = np.flatnonzero(dx * dx + dy * dy < cfg.cross_dist ** 2)
    if near.size == 0:
        return _EMPTY_EDGES, _EMPTY_EDGES
    pair_r, pair_c, xi, yi = (np.take(a, near) for a in (pair_r, pair_c, xi, yi))

    # nearest candidate node of each remaining row: lowest j among equal distances (j ascends)
    counts = np.take(nn, pair_c)
    j = concat_ranges(np.take(first, pair_c), counts)
    dx = np.repeat(xi, counts) - np.take(x, j)
    dy = np.repeat(yi, counts) - np.take(y, j)
    d2 = dx * dx + dy * dy
    row_pairs = np.flatnonzero(run_starts(pair_r))  # first (row, lane) pair of each row
    rows = np.take(pair_r, row_pairs)
    seg = np.take(exclusive_cumsum(counts), row_pairs)  # first node pair of each row
    seg_len = np.diff(np.append(seg, d2.size))
    best = np.minimum.reduceat(d2, seg)
    at_min = np.flatnonzero(d2 == np.repeat(best, seg_len))
    first_min = run_starts(np.searchsorted(seg, at_min, side="right"))
    u, v = np.take(row_i, rows), np.take(j, at_min[first_min])

    heading = np.arctan2(feats[:, 1], feats[:, 0])
    dt = np.abs(np.take(heading, u) - np.take(heading, v))
    dt = np.where(dt > np.pi, 2 * np.pi - dt, dt)
    ok = (best < cfg.cross_dist ** 2) & (dt < cfg.cross_angle)
    edges = np.stack([u, v], axis=1).astype(np.int32)
    side = np.take(g_side, np.take(row_g, rows))
    return edges[ok & (side == 0)], edges[ok & (side == 1)]


# --- graph ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LaneGraphs:
    """The lane graphs of S scenes of one map, computed together.

    `graph` is their block-diagonal union in global lane / node indices (scene s owns lanes
    `lane_base[s]:lane_base[s + 1]` and nodes `node_base[s]:node_base[s + 1]`), except that its
    `pre` / `suc` are empty: the dilated edges are kept scene-local, concatenated over scenes,
    scene s's rows of scale i being `pre[i][pre_bounds[i, s]:pre_bounds[i, s + 1]]`.
    """

    graph: LaneGraph
    lane_base: np.ndarray  # (S + 1,) int64
    node_base: np.ndarray  # (S + 1,) int64
    pre: tuple[np.ndarray, ...]
    suc: tuple[np.ndarray, ...]
    pre_bounds: np.ndarray  # (num_scales, S + 1) int64
    suc_bounds: np.ndarray

    def scenes(self) -> list[LaneGraph]:
        """Each scene's own `LaneGraph` (local indices; arrays are views where possible)."""
        g, lb, nb = self.graph, self.lane_base, self.node_base
        pairs = [_cut(e, lb) for e in (g.pre_pairs, g.suc_pairs, g.left_pairs, g.right_pairs)]
        left, right = _cut(g.left, nb), _cut(g.right, nb)
        k = g.lane_idcs - np.repeat(lb[:-1].astype(np.int32), np.diff(nb))
        pb, sb = self.pre_bounds.tolist(), self.suc_bounds.tolist()
        out = []
        for s in range(lb.size - 1):
            a, b, u, v = int(lb[s]), int(lb[s + 1]), int(nb[s]), int(nb[s + 1])
            out.append(LaneGraph(
                lane_rows=g.lane_rows[a:b], lane_ids=g.lane_ids[a:b],
                lane_offsets=(g.lane_offsets[a:b + 1] - np.int32(u)),
                ctrs=g.ctrs[u:v], feats=g.feats[u:v], turn=g.turn[u:v],
                control=g.control[u:v], intersect=g.intersect[u:v], lane_idcs=k[u:v],
                pre_pairs=pairs[0][s], suc_pairs=pairs[1][s], left_pairs=pairs[2][s],
                right_pairs=pairs[3][s],
                pre=tuple(e[i[s]:i[s + 1]] for e, i in zip(self.pre, pb, strict=True)),
                suc=tuple(e[i[s]:i[s + 1]] for e, i in zip(self.suc, sb, strict=True)),
                left=left[s], right=right[s]))
        return out


def _cut(e: np.ndarray, base: np.ndarray) -> list[np.ndarray]:
    """Rows of (E, 2) int32 `e` (sorted by e[:, 0]) per block [base[s], base[s + 1]), less
    base[s]: one int64 subtraction per row covers both columns (no borrow: both are ≥ base[s])."""
    if base.size == 2 and base[0] == 0:  # one scene: already local
        return [e]
    b = np.searchsorted(e[:, 0], base)
    local = (np.ascontiguousarray(e).view(np.int64)[:, 0] - _pair_shift(base, np.diff(b))
             ).view(np.int32).reshape(-1, 2)
    return [local[b[s]:b[s + 1]] for s in range(base.size - 1)]


def build_lane_graphs(city_map: CityMap | MapQuery, origs: np.ndarray, thetas: np.ndarray,
                      cfg: PreprocessConfig) -> LaneGraphs:
    """`build_lane_graph` of S scenes of one map at once, frames `origs` (S, 2) and `thetas`
    (S,): the same outputs scene by scene, with the numpy work done once for all of them.
    A `MapQuery` of the map makes the lane query cheaper."""
    query = city_map if isinstance(city_map, MapQuery) else None
    city_map = city_map.city_map if isinstance(city_map, MapQuery) else city_map
    origs = np.asarray(origs, dtype=np.float64).reshape(-1, 2)
    thetas = np.asarray(thetas, dtype=np.float64).reshape(-1)
    scene, rows, pts, lens = _lanes_in_range(city_map, origs, thetas, cfg, query)

    lane_offsets, ctrs, feats, lane_idcs = _nodes(pts, lens)
    pre_pairs, suc_pairs, left_pairs, right_pairs = _lane_pairs(city_map, rows, scene)
    k, pre, suc = _pre_suc_keys(lane_offsets, lane_idcs, pre_pairs, suc_pairs, cfg.num_scales)
    left, right = _left_right(lane_offsets, pre_pairs, suc_pairs, left_pairs, right_pairs,
                              ctrs, feats, cfg)
    lane_base = np.searchsorted(scene, np.arange(thetas.size + 1))
    node_base = lane_offsets[lane_base].astype(np.int64)
    first_key = (node_base << k).astype(pre[0].dtype)  # ≤ 2**(2k): fits the key dtype
    pre_b = np.array([np.searchsorted(x, first_key) for x in pre]).reshape(-1, thetas.size + 1)
    suc_b = np.array([np.searchsorted(x, first_key) for x in suc]).reshape(-1, thetas.size + 1)

    turn = np.take(np.take(city_map.turn, rows), lane_idcs)
    graph = LaneGraph(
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
        pre=(), suc=(), left=left, right=right,
    )
    return LaneGraphs(
        graph, lane_base, node_base,
        pre=tuple(_edges(x, k, node_base, b) for x, b in zip(pre, pre_b, strict=True)),
        suc=tuple(_edges(x, k, node_base, b) for x, b in zip(suc, suc_b, strict=True)),
        pre_bounds=pre_b, suc_bounds=suc_b)


def build_lane_graph(city_map: CityMap, orig: np.ndarray, theta: float,
                     cfg: PreprocessConfig) -> LaneGraph:
    """Lane graph of the scene with frame (orig, θ): docs/format.md#lane-graph.

    Lanes are every lane whose scene-frame centerline bbox overlaps `cfg.pred_range`, kept whole,
    in ascending table-row order. Lanes whose centerline has a single point have no nodes (and
    no node-level edges) but keep their lane pairs. Centerlines must not be empty.
    """
    return build_lane_graphs(city_map, orig, [theta], cfg).scenes()[0]
