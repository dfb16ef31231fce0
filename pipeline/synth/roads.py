"""Synthetic Argoverse-v1 lane graphs: MIA (grid) and PIT (irregular, curved).

`generate_city` turns a road network (`road_graph`) into lane segments in the Argoverse vector-map
convention: 10-point centerlines in driving direction, left = +90° from the heading, right-hand
traffic. Each two-way road carries 1–3 lanes per direction, chopped into consecutive segments of
random length (per lane: a jittered copy of the road's segmentation or an independent one, so
neighbours' segment boundaries and point spacings differ), plus optional extra outer lanes that
split off and/or merge back through tapered segments. Left/right neighbours link same-direction
lanes only (never across the median), one-to-one and mutual. Junctions get connector lanes
(`is_intersection`): left turns from the inner lane, right turns from the outer lane, straight from
all lanes, labelled by the heading change; ~60 % of junctions with ≥ 3 roads are traffic-controlled
(their connectors and approach segments).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..types import City, LaneSegment, TurnDirection
from .geometry import arc_length, bezier_connectors, heading, wrap_angle
from .road_graph import MIN_USABLE_M, Network, Road, block_spacing, mia_network, pit_network

N_POINTS = 10
#: Range of a lane's mean segment length at density 1; each lane draws its own.
SEGMENT_MEAN_M = (12.0, 28.0)
TAPER_M = (15.0, 30.0)
#: A connector is straight (NONE) when its heading change is below this.
STRAIGHT_MAX = np.deg2rad(40.0)
#: Densities the generator supports (denser PIT graphs lose most roads to junction setbacks).
DENSITY_RANGE = (0.1, 1.5)
#: Lane ids are base + table row.
LANE_ID_BASE = {City.MIA: 9_600_000, City.PIT: 3_100_000}
_GAP_M = 10.0  # spacing between carriageways in the concatenated interpolation table

#: Reference-line position and unit driving tangent at global reference coordinates.
Frame = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class RoadProfile:
    """Size and lane density of a synthetic city (the named ones: `profiles.PROFILES`)."""

    extent_m: float  # side of the (square) city area
    density: float  # 1.0 ≈ Argoverse downtown: ~1,000–1,500 lane nodes within ±100 m of a junction

    def __post_init__(self) -> None:
        if not DENSITY_RANGE[0] <= self.density <= DENSITY_RANGE[1]:
            raise ValueError(f"density {self.density} outside the supported range {DENSITY_RANGE}")
        if not self.extent_m >= 2.5 * block_spacing(self.density):
            raise ValueError(f"extent_m {self.extent_m} too small for density {self.density} "
                             f"(need ≥ {2.5 * block_spacing(self.density):.0f} m)")


def generate_city(city: City, profile: RoadProfile, rng: np.random.Generator) -> list[LaneSegment]:
    """Lane segments of one synthetic city, in table order (ids = LANE_ID_BASE[city] + row)."""
    build = mia_network if city is City.MIA else pit_network
    net = build(profile.extent_m, profile.density, rng)
    if not net.junction.any():
        raise ValueError(f"{profile} produced no junction; use a larger extent")
    seg_scale = min(1.3, profile.density ** -0.5)  # sparser cities also get longer segments
    return _LaneBuilder(net, rng, seg_scale).build(LANE_ID_BASE[city])


@dataclass
class _Arm:
    """One road end at a junction: lanes arriving (inner → outer) and leaving (inner → outer)."""

    incoming: list[int] = field(default_factory=list)
    outgoing: list[int] = field(default_factory=list)
    in_s: float = 0.0  # global reference coordinate of the arriving lanes' end
    out_s: float = 0.0  # ... of the leaving lanes' start


def _smoothstep(t: np.ndarray) -> np.ndarray:
    return t * t * (3.0 - 2.0 * t)


def _lane_pairs(rule: str, n_in: int, n_out: int) -> list[tuple[int, int]]:
    """(incoming lane, outgoing lane) indices, 0 = innermost, for one movement."""
    if rule == "all":  # straight (or the only exit): lane i -> lane i; extra lanes merge / split
        return [(min(i, n_in - 1), min(i, n_out - 1)) for i in range(max(n_in, n_out))]
    if rule == "inner":
        return [(0, 0)]
    if rule == "outer":
        return [(n_in - 1, n_out - 1)]
    k = max(1, n_in // 2)  # no straight exit: inner half turns left, outer half right
    if rule == "left_half":
        return [(i, min(i, n_out - 1)) for i in range(k)]
    right = list(range(k, n_in)) or [n_in - 1]
    return [(i, max(n_out - n_in + i, 0)) for i in right]


class _LaneBuilder:
    """Accumulates road segments (as reference-line intervals), then connectors."""

    def __init__(self, net: Network, rng: np.random.Generator, seg_scale: float) -> None:
        self.net, self.rng, self.seg_scale = net, rng, seg_scale
        self.tables: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (s, xy, tangent)
        self.g_end = 0.0
        self.s0: list[float] = []
        self.s1: list[float] = []
        self.off: list[float] = []  # lateral offset (left positive) at taper fraction 0
        self.dw: list[float] = []  # offset change across a taper
        self.taper: list[int] = []  # 0 none, 1 taper in (0 -> dw), 2 taper out (dw -> 0)
        self.pre: list[list[int]] = []
        self.suc: list[list[int]] = []
        self.left: list[int] = []
        self.right: list[int] = []
        self.arms: dict[int, dict[tuple[int, int], _Arm]] = defaultdict(dict)

    # ------------------------------------------------------------------ road segments

    def _segment(self, s0: float, s1: float, off: float, dw: float = 0.0, taper: int = 0) -> int:
        k = len(self.s0)
        self.s0.append(s0)
        self.s1.append(s1)
        self.off.append(off)
        self.dw.append(dw)
        self.taper.append(taper)
        self.pre.append([])
        self.suc.append([])
        self.left.append(-1)
        self.right.append(-1)
        return k

    def _link(self, a: int, b: int) -> None:
        self.suc[a].append(b)
        self.pre[b].append(a)

    def _chain(self, cuts: np.ndarray, off: float, dw: float = 0.0, taper: int = 0) -> list[int]:
        segs = [self._segment(float(a), float(b), off, dw, taper)
                for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        for a, b in zip(segs[:-1], segs[1:], strict=True):
            self._link(a, b)
        return segs

    def _cuts(self, lo: float, hi: float, forced: list[float]) -> np.ndarray:
        """Segment boundaries on [lo, hi] with random lengths, always including `forced`."""
        knots = [lo, *forced, hi]
        mean = self.rng.uniform(*SEGMENT_MEAN_M) * self.seg_scale
        out = [lo]
        for a, b in zip(knots[:-1], knots[1:], strict=True):
            n = max(1, round((b - a) / mean))
            w = np.cumsum(self.rng.uniform(0.7, 1.3, n))
            out.extend((a + (b - a) * w[:-1] / w[-1]).tolist())
            out.append(b)
        return np.array(out)

    def _jitter(self, cuts: np.ndarray) -> np.ndarray:
        """The same number of segments with each inner boundary moved by up to ±25 % of its
        shorter adjacent segment (staggered, yet mostly one-to-one with the original)."""
        out = cuts.copy()
        piece = np.diff(cuts)
        room = 0.25 * np.minimum(piece[:-1], piece[1:])
        out[1:-1] += self.rng.uniform(-1.0, 1.0, len(room)) * room
        return out

    def _extra_span(self, mode: str | None, lo: float, hi: float) -> tuple[float, float, float]:
        """(start, end, taper length) of an extra outer lane, or NaNs when there is no room."""
        none = (np.nan, np.nan, np.nan)
        if mode is None:
            return none
        taper = self.rng.uniform(*TAPER_M)
        length = hi - lo
        a = lo + self.rng.uniform(0.1, 0.35) * length if mode != "start" else lo
        b = hi - self.rng.uniform(0.1, 0.35) * length if mode != "end" else hi
        tapers = (mode != "start") + (mode != "end")
        ends_ok = (a == lo or a - lo >= 8.0) and (b == hi or hi - b >= 8.0)
        return (a, b, taper) if ends_ok and b - a >= tapers * taper + 10.0 else none

    def _match(self, inner: list[int], outer: list[int]) -> None:
        """Mutual one-to-one left/right links between two adjacent same-direction lanes: greedy by
        longitudinal overlap (≥ 3 m and ≥ 30 % of the shorter segment)."""
        if not inner or not outer:
            return
        a0, a1 = np.array([self.s0[k] for k in inner]), np.array([self.s1[k] for k in inner])
        b0, b1 = np.array([self.s0[k] for k in outer]), np.array([self.s1[k] for k in outer])
        ov = np.minimum(a1[:, None], b1[None]) - np.maximum(a0[:, None], b0[None])
        short = np.minimum((a1 - a0)[:, None], (b1 - b0)[None])
        ok = np.flatnonzero((ov >= np.maximum(3.0, 0.3 * short)).ravel())
        for flat in ok[np.argsort(-ov.ravel()[ok], kind="stable")]:
            i, j = divmod(int(flat), len(outer))
            li, rj = inner[i], outer[j]
            if self.right[li] < 0 and self.left[rj] < 0:
                self.right[li] = rj
                self.left[rj] = li

    def _carriageway(self, r: int, road: Road, forward: bool) -> None:
        """Lanes of one direction of a road."""
        side = 0 if forward else 1
        pts = road.points if forward else road.points[::-1]
        tan = road.tangents if forward else -road.tangents[::-1]
        s = arc_length(pts)
        sb = self.net.setbacks[r] if forward else self.net.setbacks[r][::-1]
        lo, hi = float(sb[0]), float(s[-1] - sb[1])
        if hi - lo < MIN_USABLE_M - 1e-6:
            raise RuntimeError(f"road {r} too short for its junctions ({hi - lo:.1f} m)")
        base = self.g_end
        self.tables.append((s + base, pts, tan))
        self.g_end = base + float(s[-1]) + _GAP_M
        lo, hi = lo + base, hi + base

        n, w, m = road.lanes[side], road.width, road.median
        offs = [-(m + (i + 0.5) * w) for i in range(n)]
        a, b, taper = self._extra_span(road.extra[side], lo, hi)
        has_extra = not np.isnan(a)
        shared = self._cuts(lo, hi, [])
        lanes = []
        for i in range(n):
            forced = [x for x in (a, b) if has_extra and i == n - 1 and lo < x < hi]
            if forced or self.rng.random() < 0.3:
                cuts = self._cuts(lo, hi, forced)
            else:
                cuts = self._jitter(shared)
            lanes.append(self._chain(cuts, offs[i]))
        for inner, outer in zip(lanes[:-1], lanes[1:], strict=True):
            self._match(inner, outer)
        first = [lane[0] for lane in lanes]
        last = [lane[-1] for lane in lanes]
        if has_extra:
            outer = lanes[-1]
            full_lo = a + taper if a > lo else a
            full_hi = b - taper if b < hi else b
            body = self._chain(self._cuts(full_lo, full_hi, []), offs[-1] - w)
            self._match(outer, body)  # tapers get no neighbours (their offset is not a lane width)
            if a > lo:  # split off the outer lane
                t_in = self._segment(a, full_lo, offs[-1], -w, 1)
                self._link(min(outer, key=lambda k: abs(self.s1[k] - a)), t_in)
                self._link(t_in, body[0])
            else:
                first.append(body[0])
            if b < hi:  # merge back into the outer lane
                t_out = self._segment(full_hi, b, offs[-1], -w, 2)
                self._link(body[-1], t_out)
                self._link(t_out, min(outer, key=lambda k: abs(self.s0[k] - b)))
            else:
                last.append(body[-1])
        start, end = (road.nodes[0], road.nodes[-1]) if forward else (road.nodes[-1], road.nodes[0])
        if self.net.junction[start]:
            arm = self.arms[start].setdefault((r, side), _Arm())
            arm.outgoing, arm.out_s = first, lo
        if self.net.junction[end]:
            arm = self.arms[end].setdefault((r, 1 - side), _Arm())
            arm.incoming, arm.in_s = last, hi

    # ------------------------------------------------------------------ geometry + connectors

    def _road_geometry(self) -> tuple[np.ndarray, Frame]:
        gs = np.concatenate([t[0] for t in self.tables])
        gxy = np.concatenate([t[1] for t in self.tables])
        gt = np.concatenate([t[2] for t in self.tables])

        def frame(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            p = np.stack([np.interp(s, gs, gxy[:, 0]), np.interp(s, gs, gxy[:, 1])], -1)
            t = np.stack([np.interp(s, gs, gt[:, 0]), np.interp(s, gs, gt[:, 1])], -1)
            return p, t / np.linalg.norm(t, axis=-1, keepdims=True)

        u = np.linspace(0.0, 1.0, N_POINTS)
        s0, s1 = np.array(self.s0)[:, None], np.array(self.s1)[:, None]
        s = s0 * (1.0 - u) + s1 * u
        kind = np.array(self.taper)[:, None]
        frac = np.where(kind == 1, _smoothstep(u), np.where(kind == 2, 1.0 - _smoothstep(u), 0.0))
        offset = np.array(self.off)[:, None] + np.array(self.dw)[:, None] * frac
        p, t = frame(s)
        normal = np.stack([-t[..., 1], t[..., 0]], -1)
        return p + offset[..., None] * normal, frame

    def _connectors(self, frame: Frame) -> list[tuple[int, int, TurnDirection, bool]]:
        """(incoming segment, outgoing segment, turn, traffic control) per connector."""
        out = []
        for node in sorted(self.arms):
            arms = [self.arms[node][k] for k in sorted(self.arms[node])]
            here: list[tuple[int, int, TurnDirection, bool]] = []
            _, t_in = frame(np.array([a.in_s for a in arms]))
            _, t_out = frame(np.array([a.out_s for a in arms]))
            h_in, h_out = heading(t_in), heading(t_out)
            ctrl = bool(self.net.controlled[node])
            for i, a in enumerate(arms):
                others = [j for j, b in enumerate(arms) if j != i and b.outgoing]
                if not a.incoming or not others:
                    continue
                delta = wrap_angle(h_out[others] - h_in[i])
                # the main exit takes every lane: straight on if there is one, else the least
                # sharp turn when all exits turn the same way; otherwise lanes split by side
                main = int(np.argmin(np.abs(delta)))
                straight = abs(delta[main]) < STRAIGHT_MAX
                if not straight and (delta > 0).any() and (delta < 0).any():
                    main = -1
                for k, (j, d) in enumerate(zip(others, delta, strict=True)):
                    if k == main:
                        rule = "all"
                        turn = TurnDirection.NONE if straight else (
                            TurnDirection.LEFT if d > 0 else TurnDirection.RIGHT)
                    elif d > 0:
                        rule, turn = ("inner" if main >= 0 else "left_half"), TurnDirection.LEFT
                    else:
                        rule, turn = ("outer" if main >= 0 else "right_half"), TurnDirection.RIGHT
                    b = arms[j]
                    for li, lj in _lane_pairs(rule, len(a.incoming), len(b.outgoing)):
                        here.append((a.incoming[li], b.outgoing[lj], turn, ctrl))
            for b in arms:  # a leaving lane nobody feeds: split the movement feeding its sibling
                fed = {b.outgoing.index(c[1]): c for c in here if c[1] in b.outgoing}
                for j, seg in enumerate(b.outgoing):
                    if j not in fed and fed:
                        c = fed[min(fed, key=lambda x: (abs(x - j), x))]
                        here.append((c[0], seg, c[2], c[3]))
            out += here
        return out

    def build(self, id_base: int) -> list[LaneSegment]:
        for r, road in enumerate(self.net.roads):
            self._carriageway(r, road, True)
            self._carriageway(r, road, False)
        road_pts, frame = self._road_geometry()
        n_road = len(road_pts)
        control = np.zeros(n_road, dtype=bool)
        for node, arms in self.arms.items():
            if self.net.controlled[node]:
                for arm in arms.values():
                    control[arm.incoming] = True
        conns = self._connectors(frame)
        src = np.array([c[0] for c in conns], dtype=np.int64)
        dst = np.array([c[1] for c in conns], dtype=np.int64)
        _, h0 = frame(np.array(self.s1)[src])
        _, h3 = frame(np.array(self.s0)[dst])
        conn_pts = bezier_connectors(road_pts[src, -1], h0, road_pts[dst, 0], h3, N_POINTS)
        pts = np.concatenate([road_pts, conn_pts])
        pts.flags.writeable = False
        for k, (a, b, _, _) in enumerate(conns):
            c = n_road + k
            self.suc[a].append(c)
            self.pre.append([a])
            self.suc.append([b])
            self.pre[b].append(c)
        ids = id_base + np.arange(len(pts), dtype=np.int64)
        lid = ids.tolist()
        left = self.left + [-1] * len(conns)
        right = self.right + [-1] * len(conns)
        turn = [TurnDirection.NONE] * n_road + [c[2] for c in conns]
        ctrl = control.tolist() + [c[3] for c in conns]
        return [
            LaneSegment(
                id=lid[k], centerline=pts[k], has_traffic_control=ctrl[k],
                turn_direction=turn[k], is_intersection=k >= n_road,
                l_neighbor_id=lid[left[k]] if left[k] >= 0 else None,
                r_neighbor_id=lid[right[k]] if right[k] >= 0 else None,
                predecessors=tuple(lid[p] for p in self.pre[k]),
                successors=tuple(lid[q] for q in self.suc[k]),
            )
            for k in range(len(pts))
        ]
