"""Road networks of the synthetic cities: junction graph, per-road attributes, reference lines.

A network is a planar graph whose edges are roads. A road runs between two end nodes (junctions,
or terminals on the city boundary) through optional pass-through nodes, and carries its lane
counts per direction, lane width, median, optional extra lanes and a dense reference polyline
(the road's centre line, along `nodes`). `setbacks` say how far from each end node the road's lanes
stop, leaving room for the junction's connector lanes.

- MIA: an axis-aligned grid with varied block sizes; streets belong to classes (multi-lane arterials
  with medians, collectors, locals); some local blocks are removed, giving T-junctions.
- PIT: a jittered point set, Delaunay-triangulated and pruned to a planar graph with junction
  degrees 2–4 and no acute corners; chains through gentle degree-2 nodes become long curved roads
  (C1 Hermite splines with perturbed end tangents); fewer lanes, often asymmetric.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

from .geometry import hermite_polyline, min_radius, unit, wrap_angle

#: Block spacing (m) at density 1; spacing scales as density ** -SPACING_EXPONENT.
BASE_SPACING_M = 96.0
SPACING_EXPONENT = 0.75
#: City factors on the spacing (MIA's many multi-lane streets make its junctions larger).
MIA_SPACING = 1.25
PIT_SPACING = 1.0
#: Smallest angle between two roads at a junction.
MIN_ARM_GAP = np.deg2rad(40.0)
#: Degree-2 nodes bending by less than this are pass-through points of a longer road.
MAX_CHAIN_BEND = np.deg2rad(80.0)
#: Lanes of a road must keep at least this much length between the two setbacks.
MIN_USABLE_M = 16.0
MIN_SETBACK_M = 3.0
HERMITE_STEP_M = 2.0

#: Extra outer lane of one direction: "mid" splits off and merges back, "end" splits off and reaches
#: the end junction, "start" leaves the start junction and merges.
EXTRA_MODES = ("mid", "end", "start")


@dataclass
class Road:
    """One two-way road between two end nodes."""

    nodes: tuple[int, ...]  # graph nodes along the road; forward = this order
    lanes: tuple[int, int]  # base lane counts (forward, backward)
    width: float  # lane width (m)
    median: float  # half-width of the median (m); 0 = painted centre line
    extra: tuple[str | None, str | None]  # extra-lane mode per direction
    angles: tuple[float, float]  # outward tangent angle at nodes[0] and at nodes[-1]
    points: np.ndarray | None = None  # (n, 2) reference polyline, forward
    tangents: np.ndarray | None = None  # (n, 2) unit tangents, forward

    @property
    def half_width(self) -> float:
        """Distance from the reference line to the outer edge of the wider side."""
        return self.median + (max(self.lanes) + (1 if any(self.extra) else 0)) * self.width


@dataclass
class Network:
    xy: np.ndarray  # (V, 2) node positions
    roads: list[Road]
    junction: np.ndarray  # (V,) bool: connector lanes are built here
    controlled: np.ndarray  # (V,) bool: junction has traffic control
    setbacks: np.ndarray  # (R, 2): lane end distance from nodes[0] / nodes[-1] along the road


def block_spacing(density: float) -> float:
    """Typical distance (m) between neighbouring junctions at a given lane density."""
    return BASE_SPACING_M * density ** -SPACING_EXPONENT


def _extra(rng: np.random.Generator, p: float) -> tuple[str | None, str | None]:
    """Extra-lane mode of each direction (None with probability 1 - p)."""
    fwd, bwd = (EXTRA_MODES[int(rng.integers(3))] if rng.random() < p else None for _ in range(2))
    return fwd, bwd


def _control(eligible: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """Traffic control at a fraction p of the eligible junctions; with two or more, at least one
    controlled and one uncontrolled (so that even tiny maps have both)."""
    ctrl = eligible & (rng.random(len(eligible)) < p)
    idx = np.flatnonzero(eligible)
    if len(idx) >= 2 and (ctrl[idx].all() or not ctrl[idx].any()):
        ctrl[idx[0]] = not ctrl[idx[0]]
    return ctrl


def _arms(roads: list[Road]) -> dict[int, list[tuple[int, int, float]]]:
    """node -> [(road, end, outward angle)], end 0 = nodes[0], 1 = nodes[-1]."""
    arms: dict[int, list[tuple[int, int, float]]] = defaultdict(list)
    for r, road in enumerate(roads):
        arms[road.nodes[0]].append((r, 0, road.angles[0]))
        arms[road.nodes[-1]].append((r, 1, road.angles[1]))
    return arms


def _setbacks(
    roads: list[Road], arms: dict[int, list[tuple[int, int, float]]], junction: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """Distance from the junction centre at which each road's lanes stop.

    For two angularly adjacent arms a, b at angle g < 150°, the outer edges of the two roads
    cross at distance (h_b + h_a cos g) / sin g along a; the lanes stop a random margin beyond the
    farthest such corner.
    """
    out = np.zeros((len(roads), 2))
    for node in sorted(arms):
        if not junction[node]:
            continue
        items = sorted(arms[node], key=lambda it: it[2])
        margin = rng.uniform(1.5, 4.0)
        ang = np.array([it[2] for it in items])
        half = np.array([roads[it[0]].half_width for it in items])
        need = np.zeros(len(items))
        for k in range(len(items)):
            j = (k + 1) % len(items)
            if j == k:
                continue
            g = (ang[j] - ang[k]) % (2 * np.pi)
            if g >= np.deg2rad(150.0):
                continue
            need[k] = max(need[k], (half[j] + half[k] * np.cos(g)) / np.sin(g))
            need[j] = max(need[j], (half[k] + half[j] * np.cos(g)) / np.sin(g))
        for (r, end, _), d in zip(items, need, strict=True):
            out[r, end] = max(d + margin, MIN_SETBACK_M)
    return out


def _reference_line(xy: np.ndarray, road: Road) -> tuple[np.ndarray, np.ndarray]:
    """Hermite spline through the road's nodes, leaving/entering the end nodes at `angles`."""
    knots = xy[list(road.nodes)]
    tang = np.empty_like(knots)
    tang[0] = unit(road.angles[0])
    tang[-1] = -unit(road.angles[1])
    inner = knots[2:] - knots[:-2]
    tang[1:-1] = inner / np.linalg.norm(inner, axis=1, keepdims=True)
    return hermite_polyline(knots, tang, HERMITE_STEP_M)


# ----------------------------------------------------------------------------------------- MIA


def _line_positions(extent: float, spacing: float, rng: np.random.Generator) -> np.ndarray:
    """Street positions across [0, extent] with varied gaps (never below 65 m), ≥ 40 m from the
    boundary (where the streets end)."""
    pos, x = [], max(40.0, rng.uniform(0.25, 0.75) * spacing)
    while x < extent - max(40.0, 0.3 * spacing):
        pos.append(x)
        x += max(65.0, spacing * rng.uniform(0.55, 1.6))
    return np.array(pos)


def _street_class(rng: np.random.Generator) -> tuple[tuple[int, int], float]:
    """(lanes forward/backward, median half-width) of a MIA street."""
    u = rng.random()
    if u < 0.25:  # arterial
        lanes = (3, 3) if rng.random() < 0.6 else (3, 2) if rng.random() < 0.5 else (2, 2)
        return lanes, rng.uniform(0.5, 2.0)
    if u < 0.6:  # collector
        return ((2, 2) if rng.random() < 0.75 else (2, 1)), 0.0
    return (1, 1), 0.0


def mia_network(extent: float, density: float, rng: np.random.Generator) -> Network:
    """Grid city: varied blocks, arterials, T-junctions where local blocks are missing."""
    spacing = MIA_SPACING * block_spacing(density)
    lines = [_line_positions(extent, spacing, rng) for _ in range(2)]  # x of N-S, y of E-W streets
    nx, ny = len(lines[0]), len(lines[1])
    xy = [(x, y) for x in lines[0] for y in lines[1]]
    classes = [[_street_class(rng) for _ in range(n)] for n in (nx, ny)]
    # edges: (u, v, axis, line index); each line runs boundary -> crossings -> boundary
    edges: list[tuple[int, int, int, int]] = []
    for axis, (n_lines, n_cross) in enumerate(((nx, ny), (ny, nx))):
        for i in range(n_lines):
            chain = [(i * ny + j) if axis == 0 else (j * ny + i) for j in range(n_cross)]
            ends = []
            for border in (0.0, extent):
                ends.append(len(xy))
                xy.append((lines[0][i], border) if axis == 0 else (border, lines[1][i]))
            chain = [ends[0], *chain, ends[1]]
            edges += [(a, b, axis, i) for a, b in zip(chain[:-1], chain[1:], strict=True)]
    xy_arr = np.array(xy, dtype=np.float64)
    n_cross = nx * ny
    degree = np.bincount([e[k] for e in edges for k in (0, 1)], minlength=len(xy))
    kept = []
    for e in edges:
        u, v, axis, i = e
        local = classes[axis][i][1] == 0.0  # arterials (with a median) are never cut
        interior = u < n_cross and v < n_cross
        if interior and local and degree[u] > 3 and degree[v] > 3 and rng.random() < 0.15:
            degree[u] -= 1
            degree[v] -= 1
            continue
        kept.append(e)
    roads = []
    for u, v, axis, i in kept:
        lanes, median = classes[axis][i]
        if rng.random() < 0.5:  # which way is "forward" does not matter; vary it
            u, v, lanes = v, u, lanes[::-1]
        a = float(np.arctan2(*(xy_arr[v] - xy_arr[u])[::-1]))
        roads.append(Road(nodes=(u, v), lanes=lanes, width=rng.uniform(3.5, 3.8),
                          median=median, extra=_extra(rng, 0.25),
                          angles=(a, float(wrap_angle(a + np.pi)))))
    junction = degree >= 3
    controlled = _control(junction, 0.65, rng)
    arms = _arms(roads)
    setbacks = _setbacks(roads, arms, junction, rng)
    for road in roads:  # straight streets
        road.points = xy_arr[list(road.nodes)]
        road.tangents = np.repeat(unit(road.angles[0])[None], 2, axis=0)
    return Network(xy_arr, roads, junction, controlled, setbacks)


# ----------------------------------------------------------------------------------------- PIT


def _remove(adj: dict[int, set[int]], u: int, v: int) -> None:
    adj[u].discard(v)
    adj[v].discard(u)


def _prune(xy: np.ndarray, adj: dict[int, set[int]]) -> None:
    """Drop edges until no junction has an acute corner or > 4 arms and no node dangles; keep the
    largest connected component."""
    def length(u: int, v: int) -> float:
        return float(np.hypot(*(xy[u] - xy[v])))

    changed = True
    while changed:
        changed = False
        for v in sorted(adj):
            while len(adj[v]) >= 2:
                nb = np.array(sorted(adj[v]))
                ang = np.arctan2(xy[nb, 1] - xy[v, 1], xy[nb, 0] - xy[v, 0])
                order = np.argsort(ang)
                gaps = (np.roll(ang[order], -1) - ang[order]) % (2 * np.pi)
                k = int(np.argmin(gaps))
                if gaps[k] >= MIN_ARM_GAP and len(nb) <= 4:
                    break
                if gaps[k] < MIN_ARM_GAP:  # drop the longer edge of the acute corner
                    cand = [int(nb[order[k]]), int(nb[order[(k + 1) % len(nb)]])]
                else:  # too many arms: drop the longest
                    cand = [int(w) for w in nb]
                worst = max(cand, key=lambda w: length(v, w))
                _remove(adj, v, worst)
                changed = True
            if len(adj[v]) == 1:
                _remove(adj, v, next(iter(adj[v])))
                changed = True
    seen: set[int] = set()
    best: set[int] = set()
    for start in sorted(adj):
        if start in seen or not adj[start]:
            continue
        comp, stack = {start}, [start]
        while stack:
            for w in adj[stack.pop()]:
                if w not in comp:
                    comp.add(w)
                    stack.append(w)
        seen |= comp
        if len(comp) > len(best):
            best = comp
    for v in list(adj):
        if v not in best:
            for w in list(adj[v]):
                _remove(adj, v, w)


def _bend(xy: np.ndarray, v: int, a: int, b: int) -> float:
    """How far a road a -> v -> b turns at v (0 = straight on)."""
    da, db = xy[a] - xy[v], xy[b] - xy[v]
    gap = abs(float(wrap_angle(np.arctan2(da[1], da[0]) - np.arctan2(db[1], db[0]))))
    return np.pi - gap


def _chains(xy: np.ndarray, adj: dict[int, set[int]],
            forced: set[int]) -> tuple[list[list[int]], np.ndarray]:
    """Split the graph into roads: maximal paths whose interior nodes are degree-2 bends of at
    most MAX_CHAIN_BEND that are not in `forced` (those become junctions)."""
    n = len(xy)
    through = np.zeros(n, dtype=bool)
    for v, nb in adj.items():
        if len(nb) == 2 and v not in forced:
            through[v] = _bend(xy, v, *sorted(nb)) <= MAX_CHAIN_BEND
    used: set[tuple[int, int]] = set()
    chains: list[list[int]] = []
    while True:
        starts = [v for v in sorted(adj) if adj[v] and not through[v]]
        for v in starts:
            for w in sorted(adj[v]):
                if (min(v, w), max(v, w)) in used:
                    continue
                path = [v, w]
                used.add((min(v, w), max(v, w)))
                while through[path[-1]]:
                    c = path[-1]
                    nxt = next(x for x in sorted(adj[c]) if x != path[-2])
                    used.add((min(c, nxt), max(c, nxt)))
                    path.append(nxt)
                chains.append(path)
        left = [v for v in sorted(adj) for w in adj[v] if (min(v, w), max(v, w)) not in used]
        if not left:
            break
        through[left[0]] = False  # a cycle of pass-through nodes: make one of them a junction
    degree = np.array([len(adj.get(v, ())) for v in range(n)])
    return chains, (degree >= 1) & ~through


def _pit_road(xy: np.ndarray, path: list[int], rng: np.random.Generator) -> Road:
    n = int(rng.choice([1, 2, 3], p=[0.5, 0.38, 0.12]))
    lanes = (n, n)
    if rng.random() < 0.25:
        other = n + 1 if n == 1 else n - 1 if n == 3 else n + int(rng.choice([-1, 1]))
        lanes = (n, other) if rng.random() < 0.5 else (other, n)
    a0 = xy[path[1]] - xy[path[0]]
    a1 = xy[path[-2]] - xy[path[-1]]
    return Road(nodes=tuple(path), lanes=lanes, width=rng.uniform(3.5, 3.8),
                median=rng.uniform(0.0, 1.5) if max(lanes) == 3 else 0.0,
                extra=_extra(rng, 0.18),
                angles=(float(np.arctan2(a0[1], a0[0])), float(np.arctan2(a1[1], a1[0]))))


def _perturb_angles(roads: list[Road], arms: dict[int, list[tuple[int, int, float]]],
                    rng: np.random.Generator) -> None:
    """Rotate end tangents (≤ 20°) so roads curve, keeping every junction corner ≥ MIN_ARM_GAP."""
    for node in sorted(arms):
        items = sorted(arms[node], key=lambda it: it[2])
        if len(items) < 2:
            continue
        ang = np.array([it[2] for it in items])
        gaps = (np.roll(ang, -1) - ang) % (2 * np.pi)
        slack = np.minimum(gaps, np.roll(gaps, 1))
        allow = np.clip((slack - MIN_ARM_GAP) / 2.0, 0.0, np.deg2rad(20.0))
        for (r, end, a), lim in zip(items, allow, strict=True):
            new = float(wrap_angle(a + rng.uniform(-lim, lim)))
            old = roads[r].angles
            roads[r].angles = (new, old[1]) if end == 0 else (old[0], new)


def pit_network(extent: float, density: float, rng: np.random.Generator) -> Network:
    """Irregular city: pruned Delaunay graph of jittered points, curved roads."""
    spacing = PIT_SPACING * block_spacing(density)
    n = int(np.ceil(extent / spacing)) + 1
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    xy = (g + rng.uniform(-0.33, 0.33, g.shape)) * (extent / (n - 1))
    xy = np.clip(xy, 0.0, extent)[rng.random(len(g)) < 0.92]
    tri = Delaunay(xy).simplices
    pairs = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [0, 2]]]), axis=1)
    pairs = np.unique(pairs, axis=0)
    length = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
    pairs = pairs[(length > 0.5 * spacing) & (length < 1.9 * spacing)]
    adj: dict[int, set[int]] = {v: set() for v in range(len(xy))}
    for u, v in pairs.tolist():
        adj[u].add(v)
        adj[v].add(u)
    _prune(xy, adj)

    def keeps_shape(v: int, drop: int) -> bool:  # v keeps ≥ 3 roads, or becomes a gentle bend
        rest = sorted(adj[v] - {drop})
        return len(rest) >= 3 or (len(rest) == 2 and _bend(xy, v, *rest) <= MAX_CHAIN_BEND)

    for u, v in sorted((a, b) for a in adj for b in adj[a] if a < b):
        if rng.random() < 0.25 and keeps_shape(u, v) and keeps_shape(v, u):
            _remove(adj, u, v)
    forced: set[int] = set()
    for _ in range(50):
        _prune(xy, adj)
        chains, junction = _chains(xy, adj, forced)
        roads = [_pit_road(xy, path, rng) for path in chains]
        arms = _arms(roads)
        _perturb_angles(roads, arms, rng)
        arms = _arms(roads)
        setbacks = _setbacks(roads, arms, junction, rng)
        n_forced, bad = len(forced), []
        for r, road in enumerate(roads):
            road.points, road.tangents = _reference_line(xy, road)
            seg = np.linalg.norm(np.diff(road.points, axis=0), axis=1).sum()
            if seg - setbacks[r].sum() < MIN_USABLE_M:
                bad.append(road)
            elif min_radius(road.points) < road.half_width + 5.0:
                if len(road.nodes) > 2:  # too tight: split at the sharpest bend
                    nodes = road.nodes
                    k = max(range(1, len(nodes) - 1),
                            key=lambda i: _bend(xy, nodes[i], nodes[i - 1], nodes[i + 1]))
                    forced.add(nodes[k])
                else:
                    bad.append(road)
        if not bad and len(forced) == n_forced:
            break
        for road in bad:
            for u, v in zip(road.nodes[:-1], road.nodes[1:], strict=True):
                _remove(adj, u, v)
    else:
        raise RuntimeError("PIT road network did not converge")
    degree = np.array([len(adj[v]) for v in range(len(xy))])
    controlled = _control(junction & (degree >= 3), 0.55, rng)
    return Network(xy, roads, junction, controlled, setbacks)
