"""Synthetic traffic on a vector map: an AGENT doing a chosen maneuver, AV, OTHERS.

Horizons. A generator makes scenes of one `Horizon`: Argoverse v1's 20 observed + 30 future
steps (`V1_HORIZON`, the default) or Argoverse 2's 50 + 60 (`AV2_HORIZON`). Below, "step 19" is
the last observed step ("now", step 49 for AV2) and "3 s" the future's length (6 s for AV2, with
the longitudinal bands of `LONGITUDINAL_X_6S`); everything else is the same model. Scenes also
carry each row's velocity and heading (`SyntheticScene`), which only the Argoverse 2 files store.

Kinematics. Every moving actor follows a lane route (a chain of successors; its polyline resampled
finely and Gaussian-smoothed over a few metres, which rounds off lane-junction kinks) at arc length
s(t) given by a speed profile made of two cubic-smoothstep speed changes (one in the history, one
later), so acceleration is continuous and speed, |acceleration| and jerk are bounded (`V_MAX`,
`A_LONG_MAX`, `JERK_MAX`); turning AGENTs and all OTHERS keep v²·curvature ≤ `A_LAT_MAX` on their
smoothed route. A smooth lateral offset (two slow sinusoids, amplitude up to
`TrafficProfile.lateral_noise`) and white measurement noise (`position_noise`) are added.

AGENT maneuvers (docs/labels.md) by `TrafficProfile.maneuver_weights` (default: maintain-speed
20 %, accelerate 20 %, decelerate 25 %, turn-left 12.5 %, turn-right 12.5 %, lane change 10 %):
- longitudinal: the scene-frame endpoint 3 s after step 19 lies within ±18° of the heading and its
  x in the class band of `LONGITUDINAL_X`. The bands do not overlap, and with the lane changes
  (which drive at maintain or accelerate speeds, half each) every band holds the same share of the
  longitudinal group, so the labels' equal-size clustering of endpoint x recovers the classes and
  the lane-change override sits on top. Step-19 speeds overlap pairwise
  (decelerate/maintain about 7-8 m/s, maintain/accelerate about 9.6-10.4 m/s).
- turn-left / turn-right: the route passes an intersection connector with that turn direction,
  entered at most 2 m before step 19, and the endpoint is ≥ 22° to the left / right.
- lane change: from a non-turn lane to its non-turn left or right neighbour (quintic lateral blend
  over the ≥ 15 m driven in 2.8-3.3 s from just after step 19); the target chain is made of
  neighbours of the route's successors up to the endpoint, so the end lane is a neighbour of the
  start lane's chain.
Each property is checked on the final (noisy, rounded) track, and the draw repeated until it holds.

Scenes are sampled like Argoverse's mined ones: with probability `near_intersection_prob` the
AGENT's step-19 position is within `near_intersection_dist` metres (along the lane graph) of an
intersection lane. The AV (always observed) and the OTHERS start on lanes within `spawn_radius`
metres of the AGENT at step 19 and drive random routes; OTHERS may be parked, enter late, leave
early, have gaps, and vanish where their route leaves the map.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.ndimage import correlate1d
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from ..argoverse2.scenario import OBS_STEPS as AV2_OBS_STEPS
from ..argoverse2.scenario import PRED_STEPS as AV2_PRED_STEPS
from ..arrays import concat_ranges
from ..constants import AV_TRACK_ID, OBS_STEPS, PRED_STEPS, SAMPLING_HZ
from ..types import CityMap, ForecastingSequence, Maneuver, ObjectType, TurnDirection

DT = 1.0 / SAMPLING_HZ

V_MAX = 20.0  # m/s
A_LONG_MAX = 3.5  # m/s², longitudinal, of the speed profiles
JERK_MAX = 6.0  # m/s³, longitudinal
A_LAT_MAX = 3.0  # m/s², v²·curvature of turning AGENTs and of OTHERS
A_CHECK = 4.0  # m/s², bound on the AGENT's finite-difference acceleration (before noise)
OTHERS_V_MAX = 16.0
HEADING_MIN_SPEED = 0.5  # m/s; slower actors take their heading from the lane (`SyntheticScene`)
_TURN_V_MAX = 10.0

#: Default AGENT maneuver weights, indexed by `Maneuver` code. Lane changes drive at maintain or
#: accelerate speeds (half each), so each endpoint-x band holds 25 % of all scenes.
MANEUVER_WEIGHTS = (0.20, 0.20, 0.25, 0.125, 0.125, 0.10)
#: Scene-frame endpoint x band (m) of each longitudinal class, 3 s after step 19.
LONGITUDINAL_X = {
    Maneuver.DECELERATE: (0.5, 16.0),
    Maneuver.MAINTAIN_SPEED: (19.0, 33.0),
    Maneuver.ACCELERATE: (36.5, 62.0),
}
#: The bands 6 s after "now" (Argoverse 2 scenes, `AV2_HORIZON`): the same speed profiles run
#: 3 s longer (decelerate 2-37 m, maintain 41-65 m, accelerate 62-108 m undrawn), cut to leave
#: 6 m gaps.
LONGITUDINAL_X_6S = {
    Maneuver.DECELERATE: (1.0, 34.0),
    Maneuver.MAINTAIN_SPEED: (40.0, 62.0),
    Maneuver.ACCELERATE: (68.0, 110.0),
}
STRAIGHT_MAX_DEG = 18.0  # |endpoint angle| of longitudinal classes and lane changes
TURN_MIN_DEG = 22.0  # |endpoint angle| of turns

#: Speed classes a lane change draws from: too little distance is driven while decelerating.
_LANE_CHANGE_SPEEDS = (Maneuver.MAINTAIN_SPEED, Maneuver.ACCELERATE)
_TURNS = {Maneuver.TURN_LEFT: TurnDirection.LEFT, Maneuver.TURN_RIGHT: TurnDirection.RIGHT}
_SPAWN_SPACING = 4.0  # m between candidate start points along lanes
_CELL = 25.0  # m, spawn-point grid
_MIN_SPAWN_GAP = 6.0  # m between the AGENT and any other actor at step 19
_AV_RADIUS = 40.0
_SPACING_AGENT = 0.25  # m, point spacing of smoothed route polylines
_SPACING_OTHERS = 1.0
_SMOOTH_SIGMA = 2.5  # m
_LANE_CHANGE_MIN_M = 15.0  # shortest distance over which the AGENT changes lane
_MAX_LANES = 24  # per route direction
_MAX_TRIES = 200
_KEY = 1e6  # separates actors in flattened arc-length keys (routes are far shorter)


@dataclass(frozen=True)
class Horizon:
    """The steps of the scenes a generator makes: `obs_steps` observed (the last one is "now")
    and `pred_steps` future ones at `SAMPLING_HZ`, and the scene-frame endpoint x band (m) of each
    longitudinal maneuver at the last step, which is where the AGENT's maneuver is defined."""

    obs_steps: int
    pred_steps: int
    longitudinal_x: Mapping[Maneuver, tuple[float, float]] = field(hash=False, compare=False)

    @property
    def total_steps(self) -> int:
        return self.obs_steps + self.pred_steps

    @property
    def now(self) -> float:
        """Time (s) of the last observed step."""
        return (self.obs_steps - 1) * DT

    @property
    def times(self) -> np.ndarray:
        """Times (s) of all steps."""
        return np.arange(self.total_steps) * DT


#: Argoverse v1 scenes: 20 observed + 30 future steps, maneuvers 3 s after step 19.
V1_HORIZON = Horizon(OBS_STEPS, PRED_STEPS, LONGITUDINAL_X)
#: Argoverse 2 scenes: 50 observed + 60 future steps, maneuvers 6 s after step 49.
AV2_HORIZON = Horizon(AV2_OBS_STEPS, AV2_PRED_STEPS, LONGITUDINAL_X_6S)


@dataclass(frozen=True)
class TrafficProfile:
    """Knobs of the traffic generator (the named ones: `profiles.PROFILES`)."""

    min_others: int = 5  # OTHERS tracks per sequence
    max_others: int = 40
    near_intersection_prob: float = 0.9
    near_intersection_dist: float = 40.0  # m along the lane graph, AGENT at step 19
    spawn_radius: float = 80.0  # m around the AGENT at step 19
    full_track_prob: float = 0.2  # OTHERS observed at every step (else late start / early end)
    gap_prob: float = 0.15  # OTHERS with a run of 1-4 missing steps
    static_prob: float = 0.1  # parked OTHERS
    lateral_noise: float = 0.3  # m, largest smooth lateral offset from the centerline
    position_noise: float = 0.01  # m, standard deviation of the measurement noise
    maneuver_weights: tuple[float, ...] = MANEUVER_WEIGHTS  # by Maneuver code, see there


@dataclass(frozen=True)
class SyntheticScene:
    sequence: ForecastingSequence  # AGENT = track 0, then AV and OTHERS sorted by TRACK_ID
    maneuver: Maneuver  # the AGENT's true maneuver over the whole 5 s (also for test scenes)
    agent_lane_ids: tuple[int, ...]  # lanes of the AGENT's route around its track
    #: Per row of `sequence`: velocity (R, 2) m/s and heading (R,) rad of the noise-free motion
    #: (`_velocity_heading`); the Argoverse 2 writer stores them, the v1 CSVs have no such column.
    velocity: np.ndarray | None = None
    heading: np.ndarray | None = None


class _Speed(NamedTuple):
    """Speed profiles (arrays (n,)): v0, then +d1 over [t1, t1 + tau1], +d2 over [t2, t2 + tau2]."""

    v0: np.ndarray
    d1: np.ndarray
    t1: np.ndarray
    tau1: np.ndarray
    d2: np.ndarray
    t2: np.ndarray
    tau2: np.ndarray


def _smooth_integral(u: np.ndarray) -> np.ndarray:
    """Integral from 0 to u of the cubic smoothstep (0 before 0, 1 after 1)."""
    c = np.clip(u, 0.0, 1.0)
    return c ** 3 - 0.5 * c ** 4 + np.maximum(u - 1.0, 0.0)


def _tau_min(dv: np.ndarray) -> np.ndarray:
    """Shortest smoothstep duration of a speed change dv within the acceleration and jerk bounds."""
    a = np.abs(dv)
    return np.maximum(np.maximum(1.5 * a / A_LONG_MAX, np.sqrt(6.0 * a / JERK_MAX)), 0.5)


def _arc(p: _Speed, t: np.ndarray, now: float) -> np.ndarray:
    """Arc length s(t) - s(now) of the profiles (n,) at times t (m,): (n, m)."""
    t = t[None, :]
    s = p.v0[:, None] * (t - now)
    for d, t0, tau in ((p.d1, p.t1, p.tau1), (p.d2, p.t2, p.tau2)):
        d, t0, tau = d[:, None], t0[:, None], tau[:, None]
        s = s + d * tau * (_smooth_integral((t - t0) / tau) - _smooth_integral((now - t0) / tau))
    return s


def _wobble(n: int, amplitude: float, rng: np.random.Generator, times: np.ndarray
            ) -> np.ndarray:
    """Smooth lateral offsets (n, len(times)): two sinusoids, periods 5-12 s, |offset| ≤ amp."""
    amp = rng.uniform(0.0, amplitude, (n, 1))
    mix = rng.random((n, 1))
    omega = 2 * np.pi / rng.uniform(5.0, 12.0, (n, 2))
    phase = rng.uniform(0.0, 2 * np.pi, (n, 2))
    wave = np.sin(omega[:, :, None] * times + phase[:, :, None])
    return amp * (mix * wave[:, 0] + (1 - mix) * wave[:, 1])


@dataclass(frozen=True)
class _Paths:
    """Polylines of several actors, flattened, with arc length from each polyline's start."""

    xy: np.ndarray  # (P, 2)
    s: np.ndarray  # (P,)
    key: np.ndarray  # (P,) s + owner * _KEY, increasing
    start: np.ndarray  # (N + 1,) point offsets

    @classmethod
    def build(cls, xy: np.ndarray, owner: np.ndarray, n: int) -> _Paths:
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        seg[owner[1:] != owner[:-1]] = 0.0
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        start = np.searchsorted(owner, np.arange(n + 1))
        s = cum - cum[start[:-1]][owner]
        return cls(xy, s, s + owner * _KEY, start)

    @property
    def length(self) -> np.ndarray:
        return self.s[self.start[1:] - 1]

    def curvature(self) -> np.ndarray:
        """Unsigned curvature (1/m) at every point; 0 at each polyline's ends."""
        d = np.diff(self.xy, axis=0)
        seg = np.linalg.norm(d, axis=1)
        h = np.arctan2(d[:, 1], d[:, 0])
        k = np.zeros(len(self.xy))
        k[1:-1] = (np.abs((np.diff(h) + np.pi) % (2 * np.pi) - np.pi)
                   / np.maximum(0.5 * (seg[1:] + seg[:-1]), 1e-6))
        k[self.start[:-1]] = k[self.start[1:] - 1] = 0.0
        return k

    def at(self, owner: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and unit tangents at arc lengths s of polylines `owner` (same shapes)."""
        i = np.searchsorted(self.key, s + owner * _KEY, side="right") - 1
        i = np.clip(i, self.start[owner], self.start[owner + 1] - 2)
        a, b = self.xy[i], self.xy[i + 1]
        ds = np.maximum(self.s[i + 1] - self.s[i], 1e-9)
        f = np.clip((s - self.s[i]) / ds, 0.0, 1.0)[..., None]
        d = b - a
        return a + f * d, d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)


def _smooth(raw: _Paths, spacing: float) -> _Paths:
    """Resample every polyline every ~`spacing` m and smooth it with a Gaussian of _SMOOTH_SIGMA m.

    Lane junctions of real maps have heading kinks; this spreads them over a few metres (a path
    of radius R moves ~sigma²/2R inwards). Ends are odd-reflected, so they stay put. Points must
    be closer than an actor moves in a step, or finite differences of its track see the vertices.
    """
    n = len(raw.start) - 1
    length = raw.length
    m = np.maximum(1, np.round(length / spacing)).astype(np.int64)  # segments per path
    h = length / m
    owner = np.repeat(np.arange(n), m + 1)
    start = np.concatenate([[0], np.cumsum(m + 1)])
    s = (np.arange(start[-1]) - start[owner]) * h[owner]
    pts, _ = raw.at(owner, s)
    k = int(np.ceil(3.0 * _SMOOTH_SIGMA / spacing))
    q = np.arange(-k, m.max() + 1 + k)[None, :]
    mm = m[:, None]
    idx = np.clip(np.where(q < 0, -q, np.where(q > mm, 2 * mm - q, q)), 0, mm)
    val = pts[start[:-1, None] + idx]  # (n, J, 2)
    end = np.where(q < 0, 0, mm)[..., None]
    flip = (q < 0) | (q > mm)
    val = np.where(flip[..., None], 2.0 * pts[start[:-1, None] + end[..., 0]] - val, val)
    w = np.exp(-0.5 * (np.arange(-k, k + 1) * spacing / _SMOOTH_SIGMA) ** 2)
    out = correlate1d(val, w / w.sum(), axis=1)[:, k:-k]
    return _Paths.build(out[np.arange(out.shape[1])[None, :] <= mm], owner, n)


def _normal(t: np.ndarray) -> np.ndarray:
    return np.stack([-t[..., 1], t[..., 0]], axis=-1)


def _project(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Nearest points on the polyline (k, 2) to the points q (m, 2)."""
    a, ab = poly[:-1], np.diff(poly, axis=0)
    t = np.einsum("mkd,kd->mk", q[:, None] - a, ab) / np.maximum((ab * ab).sum(axis=1), 1e-12)
    c = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    j = ((q[:, None] - c) ** 2).sum(axis=2).argmin(axis=1)
    return c[np.arange(len(q)), j]


def scene_endpoint(xy: np.ndarray, obs_steps: int = OBS_STEPS) -> np.ndarray:
    """Scene-frame (docs/format.md#scene-frame) position of a whole track's (T, 2) last point;
    "now" is step `obs_steps` - 1."""
    v = xy[obs_steps - 2] - xy[obs_steps - 1]
    theta = np.pi - np.arctan2(v[1], v[0])
    c, s = np.cos(theta), np.sin(theta)
    d = xy[-1] - xy[obs_steps - 1]
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])


def _signature_ok(xy: np.ndarray, maneuver: Maneuver, longitudinal: Maneuver,
                  horizon: Horizon) -> bool:
    x, y = scene_endpoint(xy, horizon.obs_steps)
    angle = np.degrees(np.arctan2(y, x))
    if maneuver == Maneuver.TURN_LEFT:
        return bool(angle >= TURN_MIN_DEG)
    if maneuver == Maneuver.TURN_RIGHT:
        return bool(angle <= -TURN_MIN_DEG)
    lo, hi = horizon.longitudinal_x[longitudinal]
    return bool(abs(angle) <= STRAIGHT_MAX_DEG and lo <= x <= hi)


def _kinematics_ok(xy: np.ndarray) -> bool:
    v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / DT
    a = np.linalg.norm(np.diff(xy, 2, axis=0), axis=1) / DT ** 2
    return bool(v.max() <= V_MAX and a.max() <= A_CHECK)


def _velocity_heading(clean: np.ndarray, tangent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (..., T, 2) in m/s and heading (..., T) in rad of noise-free tracks (..., T, 2):
    central differences (one-sided at the ends); the heading is the velocity's direction, or the
    path tangent's where the actor is slower than `HEADING_MIN_SPEED` (parked, stopping)."""
    vel = np.gradient(clean, DT, axis=-2)
    moving = np.linalg.norm(vel, axis=-1) >= HEADING_MIN_SPEED
    heading = np.where(moving, np.arctan2(vel[..., 1], vel[..., 0]),
                       np.arctan2(tangent[..., 1], tangent[..., 0]))
    return vel, heading


class TrafficGenerator:
    """Generates scenes on one city map; routing and spawn structures are built once here."""

    def __init__(self, city_map: CityMap, profile: TrafficProfile,
                 horizon: Horizon = V1_HORIZON):
        self.map, self.profile, self.horizon = city_map, profile, horizon
        h = horizon
        self._now, self._times = h.now, h.times
        # Route lengths (m) behind / ahead of the spawn point: the OTHERS' history and future at
        # OTHERS_V_MAX; a turning AGENT's whole scene and its future at _TURN_V_MAX.
        self._others_back = (h.obs_steps - 1) / SAMPLING_HZ * OTHERS_V_MAX + 5.0
        self._others_ahead = h.pred_steps / SAMPLING_HZ * OTHERS_V_MAX + 5.0
        self._turn_back = h.total_steps / SAMPLING_HZ * _TURN_V_MAX + 7.0
        self._turn_ahead = h.pred_steps / SAMPLING_HZ * _TURN_V_MAX + 7.0
        m = city_map
        n_lanes = m.num_lanes
        self._pts = m.centerline_points
        off = m.centerline_offsets
        self._pt_off = off[:-1]
        self._npts = np.diff(off)
        lane_of = np.repeat(np.arange(n_lanes), self._npts)
        seg = np.linalg.norm(np.diff(self._pts, axis=0), axis=1)
        inner = lane_of[1:] == lane_of[:-1]
        seg[~inner] = 0.0
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        pt_s = cum - cum[off[:-1]][lane_of]
        self._len = np.where(self._npts > 1, pt_s[np.maximum(off[1:] - 1, 0)], 0.0)
        self._first = self._pts[np.minimum(off[:-1], len(self._pts) - 1)]
        self._last = self._pts[np.maximum(off[1:] - 1, 0)]
        self._turn = m.turn.astype(np.int64)
        self._left, self._right = m.left.astype(np.int64), m.right.astype(np.int64)

        self._suc = (m.suc_offsets, m.suc_rows.astype(np.int64))
        self._pre = (m.pre_offsets, m.pre_rows.astype(np.int64))
        owner = np.repeat(np.arange(n_lanes), np.diff(m.suc_offsets))
        straight = self._turn[self._suc[1]] == TurnDirection.NONE
        has_straight = np.bincount(owner[straight], minlength=n_lanes) > 0
        keep = straight | ~has_straight[owner]  # prefer NONE successors where there are some
        self._suc_straight = (np.concatenate([[0], np.cumsum(np.bincount(owner[keep],
                                                                          minlength=n_lanes))]),
                              self._suc[1][keep])

        # Candidate start points every ~_SPAWN_SPACING metres along every lane.
        ok = self._len > 0.5
        cnt = np.where(ok, np.maximum(1, np.floor(self._len / _SPAWN_SPACING)), 0).astype(np.int64)
        self._sp_lane = np.repeat(np.arange(n_lanes), cnt)
        k = concat_ranges(np.zeros(n_lanes, dtype=np.int64), cnt)
        self._sp_s = (k + 0.5) * self._len[self._sp_lane] / cnt[self._sp_lane]
        lanes_path = _Paths(self._pts, pt_s, pt_s + lane_of * _KEY, off)
        self._sp_xy, _ = lanes_path.at(self._sp_lane, self._sp_s)
        self._build_grid()

        dist = self._intersection_distance()
        none = self._turn[self._sp_lane] == TurnDirection.NONE
        near = dist <= profile.near_intersection_dist
        nb_ok = np.zeros(n_lanes, dtype=bool)
        for nb in (self._left, self._right):
            nb_ok |= (nb >= 0) & (self._turn[np.maximum(nb, 0)] == TurnDirection.NONE)
        lc = none & nb_ok[self._sp_lane] & ~m.is_intersection[self._sp_lane]
        self._pools = {
            "straight": (np.flatnonzero(none & near), np.flatnonzero(none)),
            "lane_change": (np.flatnonzero(lc & near), np.flatnonzero(lc)),
        }
        has_pre = np.diff(m.pre_offsets) > 0
        self._turn_pools = {mv: np.flatnonzero((self._turn == td) & has_pre & ok)
                            for mv, td in _TURNS.items()}
        available = np.array([
            self._pools["straight"][1].size > 0,
            self._pools["straight"][1].size > 0,
            self._pools["straight"][1].size > 0,
            self._turn_pools[Maneuver.TURN_LEFT].size > 0,
            self._turn_pools[Maneuver.TURN_RIGHT].size > 0,
            self._pools["lane_change"][1].size > 0,
        ])
        w = np.asarray(profile.maneuver_weights, dtype=np.float64) * available
        if w.sum() <= 0:
            raise ValueError(f"map {m.source or m.city.value!r} has no lane a maneuver can use")
        self.available = tuple(Maneuver(i) for i in np.flatnonzero(w > 0))
        self._cum_weights = np.cumsum(w / w.sum())

    # ---- precomputation -------------------------------------------------------------------

    def _build_grid(self) -> None:
        xy = self._sp_xy
        self._grid_lo = xy.min(axis=0) if len(xy) else np.zeros(2)
        cells = np.floor((xy - self._grid_lo) / _CELL).astype(np.int64)
        self._grid_ny = int(cells[:, 1].max()) + 1 if len(xy) else 1
        self._grid_nx = int(cells[:, 0].max()) + 1 if len(xy) else 1
        key = cells[:, 0] * self._grid_ny + cells[:, 1]
        self._grid_order = np.argsort(key, kind="stable")
        self._grid_key = key[self._grid_order]

    def _intersection_distance(self) -> np.ndarray:
        """Lane-graph distance (m) of every spawn point to the nearest intersection lane."""
        m, n = self.map, self.map.num_lanes
        inter = np.flatnonzero(m.is_intersection)
        if inter.size == 0:
            return np.full(len(self._sp_lane), np.inf)
        src = np.repeat(np.arange(n), np.diff(m.suc_offsets))
        dst = self._suc[1]
        pair = np.unique(src * n + dst)
        src, dst = pair // n, pair % n
        length = np.maximum(self._len, 1e-3)
        # ahead: start of lane r -> start of the next intersection lane (edge r->s weighs len r)
        g = csr_matrix((length[src], (dst, src)), shape=(n, n))
        ahead = dijkstra(g, indices=inter, min_only=True)
        # behind: end of the last intersection lane -> end of lane r (edge r->s weighs len s)
        g = csr_matrix((length[dst], (src, dst)), shape=(n, n))
        behind = dijkstra(g, indices=inter, min_only=True)
        lane, s = self._sp_lane, self._sp_s
        d = np.minimum(ahead[lane] - s, behind[lane] - (self._len[lane] - s))
        return np.where(m.is_intersection[lane], 0.0, d)

    # ---- routing --------------------------------------------------------------------------

    def _spawn_near(self, c: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
        """Spawn points within r of c and their distances."""
        lo = np.floor((c - r - self._grid_lo) / _CELL).astype(np.int64)
        hi = np.floor((c + r - self._grid_lo) / _CELL).astype(np.int64)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, [self._grid_nx - 1, self._grid_ny - 1])
        if np.any(hi < lo):
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        ix, iy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1),
                             indexing="ij")
        keys = (ix * self._grid_ny + iy).ravel()
        a = np.searchsorted(self._grid_key, keys, side="left")
        b = np.searchsorted(self._grid_key, keys, side="right")
        idx = self._grid_order[concat_ranges(a, b - a)]
        d = np.linalg.norm(self._sp_xy[idx] - c, axis=1)
        return idx[d <= r], d[d <= r]

    def _walk(self, start: np.ndarray, have: np.ndarray, need: np.ndarray | float,
              graph: tuple[np.ndarray, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Random lane chains from `start` (n,) until `need` metres beyond `have` (n, K; -1 pad)."""
        n = len(start)
        off, rows = graph
        out = np.full((n, _MAX_LANES), -1, dtype=np.int64)
        out[:, 0] = cur = start
        have = np.asarray(have, dtype=np.float64).copy()
        active = have < need
        k = 1
        while k < _MAX_LANES and active.any():
            o = off[cur]
            deg = off[cur + 1] - o
            can = active & (deg > 0)
            if not can.any():
                break
            pick = o + np.minimum((rng.random(n) * deg).astype(np.int64), np.maximum(deg - 1, 0))
            cur = np.where(can, rows[np.where(can, pick, 0)], cur)
            out[can, k] = cur[can]
            have = have + np.where(can, self._len[cur], 0.0)
            active = can & (have < need)
            k += 1
        return out[:, :k]

    def _routes(self, start: np.ndarray, s0: np.ndarray, back: np.ndarray | float,
                ahead: np.ndarray | float, rng: np.random.Generator,
                straight: bool = False) -> tuple[np.ndarray, int]:
        """Routes (n, K) covering `back` m before and `ahead` m after (start, s0); anchor column."""
        b = self._walk(start, s0, back, self._pre, rng)
        f = self._walk(start, self._len[start] - s0, ahead,
                       self._suc_straight if straight else self._suc, rng)
        return np.concatenate([b[:, :0:-1], f], axis=1), b.shape[1] - 1

    def _paths(self, routes: np.ndarray, spacing: float = _SPACING_AGENT
               ) -> tuple[_Paths, np.ndarray]:
        """Smoothed polylines of routes (n, K) and the arc length where each route lane starts."""
        valid = routes >= 0
        r = np.where(valid, routes, 0)
        lens = np.where(valid, self._len[r], 0.0)
        gaps = np.zeros_like(lens)
        gaps[:, :-1] = np.where(valid[:, 1:] & valid[:, :-1],
                                np.linalg.norm(self._first[r[:, 1:]] - self._last[r[:, :-1]],
                                               axis=-1), 0.0)
        step = lens + gaps
        lane_start = np.cumsum(step, axis=1) - step
        owner_k, k = np.nonzero(valid)
        rows = routes[owner_k, k]
        cnt = self._npts[rows]
        xy = self._pts[concat_ranges(self._pt_off[rows], cnt)]
        owner = np.repeat(owner_k, cnt)
        keep = np.ones(len(xy), dtype=bool)
        keep[1:] = (owner[1:] != owner[:-1]) | (np.abs(xy[1:] - xy[:-1]).max(axis=1) > 1e-6)
        return _smooth(_Paths.build(xy[keep], owner[keep], len(routes)), spacing), lane_start

    @staticmethod
    def _lanes_on(route: np.ndarray, lane_start: np.ndarray, lens: np.ndarray,
                  lo: float, hi: float) -> list[int]:
        """Route lanes (rows) whose arc-length span meets [lo, hi]."""
        ok = (route >= 0) & (lane_start <= hi) & (lane_start + lens >= lo)
        return route[ok].tolist()

    # ---- AGENT ----------------------------------------------------------------------------

    def _agent_speed(self, kind: Maneuver, rng: np.random.Generator,
                     cap: float = V_MAX, n: int = 32) -> _Speed | None:
        """One speed profile for the AGENT's (longitudinal or turn) class, or None."""
        u = rng.uniform
        if kind == Maneuver.MAINTAIN_SPEED:
            v19 = u(7.0, 10.4, n)
            d2 = v19 * u(-0.04, 0.04, n)
        elif kind == Maneuver.ACCELERATE:
            v19 = u(8.0, 14.0, n)
            d2 = u(3.0, 8.0, n)
        elif kind == Maneuver.DECELERATE:
            v19 = u(2.5, 9.0, n)
            d2 = -v19 * u(0.4, 1.0, n)
        else:  # turn
            v19 = u(max(2.5, 0.5 * cap), max(2.6, cap), n)
            d2 = u(-1.0, 1.5, n)
        d1, t1 = u(-1.5, 1.5, n), u(-1.0, 1.0, n)
        tau1 = _tau_min(d1) * u(1.0, 1.5, n)
        now = self._now
        t2 = u(now, now + 0.5, n)
        tau2 = _tau_min(d2) * u(1.0, 1.4, n)
        p = _Speed(v19 - d1, d1, t1, tau1, d2, t2, tau2)
        top = np.maximum(np.maximum(p.v0, v19), v19 + d2)
        ok = (t1 + tau1 <= now) & (p.v0 >= 0) & (top <= min(cap, V_MAX - 0.5))
        future = _arc(p, self._times[-1:], now)[:, 0]
        bands = self.horizon.longitudinal_x
        if kind in bands:
            lo, hi = bands[kind]
            ok &= (future >= lo + 0.5) & (future <= hi - 0.5)
        else:
            ok &= v19 + d2 >= 1.0
        i = np.flatnonzero(ok)
        return None if i.size == 0 else _Speed(*(a[i[:1]] for a in p))

    def _anchor(self, pool: str, rng: np.random.Generator) -> tuple[int, float]:
        near, every = self._pools[pool]
        cands = near if near.size and rng.random() < self.profile.near_intersection_prob else every
        sp = int(cands[rng.integers(cands.size)])
        lane = int(self._sp_lane[sp])
        s0 = float(np.clip(self._sp_s[sp] + rng.uniform(-0.5, 0.5) * _SPAWN_SPACING,
                           0.0, self._len[lane]))
        return lane, s0

    def _agent_straight(self, kind: Maneuver, rng: np.random.Generator
                        ) -> tuple[np.ndarray, list[int], np.ndarray] | None:
        p = self._agent_speed(kind, rng)
        if p is None:
            return None
        arc = _arc(p, self._times, self._now)[0]
        lane, s0 = self._anchor("straight", rng)
        routes, col = self._routes(np.array([lane]), np.array([s0]), 5.0 - arc[0],
                                   arc[-1] + 5.0, rng, straight=True)
        paths, lane_start = self._paths(routes)
        s = lane_start[0, col] + s0 + arc
        if s[0] < 0 or s[-1] > paths.length[0]:
            return None
        xy, tan = paths.at(np.zeros(len(s), dtype=np.int64), s)
        xy += self._wobble_agent(rng)[:, None] * _normal(tan)
        lens = self._len[np.maximum(routes[0], 0)]
        return xy, self._lanes_on(routes[0], lane_start[0], lens, s[0], s[-1]), tan

    def _agent_turn(self, maneuver: Maneuver, rng: np.random.Generator
                    ) -> tuple[np.ndarray, list[int], np.ndarray] | None:
        pool = self._turn_pools[maneuver]
        conn = int(pool[rng.integers(pool.size)])
        routes, col = self._routes(np.array([conn]), np.zeros(1), self._turn_back,
                                   self._turn_ahead, rng, straight=True)
        paths, lane_start = self._paths(routes)
        s_conn = lane_start[0, col]
        near = np.abs(paths.s - (s_conn + 0.5 * self._len[conn])) <= 0.5 * self._len[conn] + 10.0
        kappa = paths.curvature()[near].max(initial=1e-9)
        p = self._agent_speed(maneuver, rng, cap=min(_TURN_V_MAX, np.sqrt(A_LAT_MAX / kappa)))
        if p is None:
            return None
        arc = _arc(p, self._times, self._now)[0]
        future = arc[-1]
        start = s_conn + np.linspace(-future, 2.0, 41)
        start = start[(start + arc[0] >= 0) & (start + future <= paths.length[0])]
        if start.size == 0:
            return None
        obs = self.horizon.obs_steps
        s = start[:, None] + arc[[obs - 2, obs - 1, -1]]
        pts, _ = paths.at(np.zeros(s.shape, dtype=np.int64), s)
        head = pts[:, 1] - pts[:, 0]
        end = pts[:, 2] - pts[:, 1]
        angle = np.degrees(np.arctan2(head[:, 0] * end[:, 1] - head[:, 1] * end[:, 0],
                                      (head * end).sum(axis=1)))
        sign = 1.0 if maneuver == Maneuver.TURN_LEFT else -1.0
        good = np.flatnonzero(sign * angle >= TURN_MIN_DEG + 3.0)
        if good.size == 0:
            return None
        s = start[good[rng.integers(good.size)]] + arc
        xy, tan = paths.at(np.zeros(len(s), dtype=np.int64), s)
        xy += self._wobble_agent(rng)[:, None] * _normal(tan)
        lens = self._len[np.maximum(routes[0], 0)]
        return xy, self._lanes_on(routes[0], lane_start[0], lens, s[0], s[-1]), tan

    def _agent_lane_change(self, kind: Maneuver, rng: np.random.Generator
                           ) -> tuple[np.ndarray, list[int], np.ndarray] | None:
        p = self._agent_speed(kind, rng)
        if p is None:
            return None
        arc = _arc(p, self._times, self._now)[0]
        lane, s0 = self._anchor("lane_change", rng)
        sides = [nb for nb in (self._left, self._right)
                 if nb[lane] >= 0 and self._turn[nb[lane]] == TurnDirection.NONE]
        side = sides[rng.integers(len(sides))]
        routes, col = self._routes(np.array([lane]), np.array([s0]), 5.0 - arc[0],
                                   arc[-1] + 5.0, rng, straight=True)
        r1 = routes[0, col:]
        r1 = r1[r1 >= 0]
        target = [int(side[lane])]
        for row in r1[1:]:
            nb, (o, e) = int(side[row]), self._suc[0][target[-1]:target[-1] + 2]
            if nb < 0 or self._turn[nb] != TurnDirection.NONE or nb not in self._suc[1][o:e]:
                break
            target.append(nb)
        both = np.full((2, routes.shape[1]), -1, dtype=np.int64)
        both[0] = routes[0]
        both[1, col:col + len(target)] = target
        paths, lane_start = self._paths(both)
        s = lane_start[0, col] + s0 + arc
        linked_end = lane_start[0, col + len(target) - 1] + self._len[target[-1]]
        if s[0] < 0 or s[-1] > min(paths.length[0], linked_end - 1.0):
            return None
        # The blend follows arc length over the distance driven in [t_lc, t_lc + tau], so a
        # slowing AGENT also slows its sideways motion (heading ≤ ~25° off the lane).
        t_lc, tau = rng.uniform(self._now, self._now + 0.4), rng.uniform(2.8, 3.3)
        s_lc, s_done = lane_start[0, col] + s0 + _arc(p, np.array([t_lc, t_lc + tau]),
                                                      self._now)[0]
        w = np.clip((s - s_lc) / max(s_done - s_lc, 1e-9), 0.0, 1.0)
        w = w ** 3 * (10 - 15 * w + 6 * w ** 2)
        if s_done - s_lc < _LANE_CHANGE_MIN_M or w[-1] < 0.9:
            return None
        p1, tan = paths.at(np.zeros(len(s), dtype=np.int64), s)
        p2 = _project(p1, paths.xy[paths.start[1]:paths.start[2]])
        if np.linalg.norm(p2 - p1, axis=1)[w > 0].max() > 6.0:
            return None
        xy = p1 + w[:, None] * (p2 - p1) + self._wobble_agent(rng)[:, None] * _normal(tan)
        lens = self._len[np.maximum(both, 0)]
        lanes = (self._lanes_on(both[0], lane_start[0], lens[0], s[0], s[-1])
                 + self._lanes_on(both[1], lane_start[0], lens[1], s_lc, s[-1]))
        return xy, lanes, tan

    def _wobble_agent(self, rng: np.random.Generator) -> np.ndarray:
        return _wobble(1, self.profile.lateral_noise, rng, self._times)[0]

    def _agent(self, maneuver: Maneuver, rng: np.random.Generator
               ) -> tuple[np.ndarray, list[int], np.ndarray, np.ndarray]:
        """The AGENT's (T, 2) observed track over the whole horizon, its route lanes (rows), and
        its (T, 2) velocity and (T,) heading."""
        kind = maneuver  # speed class
        if maneuver == Maneuver.LANE_CHANGE:
            kind = _LANE_CHANGE_SPEEDS[rng.integers(len(_LANE_CHANGE_SPEEDS))]
        for _ in range(_MAX_TRIES):
            if maneuver in _TURNS:
                out = self._agent_turn(maneuver, rng)
            elif maneuver == Maneuver.LANE_CHANGE:
                out = self._agent_lane_change(kind, rng)
            else:
                out = self._agent_straight(maneuver, rng)
            if out is None or not _kinematics_ok(out[0]):
                continue
            xy = np.round(out[0] + rng.normal(0.0, self.profile.position_noise, out[0].shape), 4)
            if _signature_ok(xy, maneuver, kind, self.horizon):
                return (xy, out[1], *_velocity_heading(out[0], out[2]))
        raise RuntimeError(f"could not place a {maneuver.name} AGENT on map "
                           f"{self.map.source or self.map.city.value!r} in {_MAX_TRIES} tries")

    # ---- AV and OTHERS --------------------------------------------------------------------

    def _others(self, centre: np.ndarray, n_others: int, num_steps: int,
                rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tracks (1 + k, num_steps, 2) and validity of the AV (row 0) and k ≤ n_others OTHERS,
        and their velocities (1 + k, num_steps, 2) and headings (1 + k, num_steps)."""
        prof = self.profile
        n = 1 + n_others + max(4, n_others // 2)  # spare OTHERS replace those never observed
        idx, dist = self._spawn_near(centre, prof.spawn_radius)
        if np.any(dist > _MIN_SPAWN_GAP):
            idx, dist = idx[dist > _MIN_SPAWN_GAP], dist[dist > _MIN_SPAWN_GAP]
        if idx.size == 0:
            idx, dist = self._spawn_near(centre, 1e9)
        av_pool = idx[dist <= _AV_RADIUS] if np.any(dist <= _AV_RADIUS) else idx
        sp = np.concatenate([av_pool[rng.integers(av_pool.size, size=1)],
                             rng.choice(idx, n - 1, replace=idx.size < n - 1)])
        lane = self._sp_lane[sp]
        s0 = np.clip(self._sp_s[sp] + rng.uniform(-0.5, 0.5, n) * _SPAWN_SPACING, 0.0,
                     self._len[lane])
        routes, col = self._routes(lane, s0, self._others_back, self._others_ahead, rng)
        paths, lane_start = self._paths(routes, _SPACING_OTHERS)

        u = rng.uniform
        kappa = np.full(n, 1e-9)
        np.maximum.at(kappa, np.repeat(np.arange(n), np.diff(paths.start)), paths.curvature())
        cap = np.minimum(np.sqrt(A_LAT_MAX / kappa), OTHERS_V_MAX)
        static = u(0.0, 1.0, n) < prof.static_prob
        static[0] = False
        v0 = cap * u(0.0, 1.0, n)
        d1 = np.clip(u(-2.0, 2.0, n), -v0, cap - v0)
        d2 = np.clip(u(-3.0, 3.0, n), -(v0 + d1), cap - v0 - d1)
        t1 = u(-1.5, 3.5, n)
        tau1 = _tau_min(d1) * u(1.0, 1.5, n)
        t2 = t1 + tau1 + u(0.0, 1.5, n)
        tau2 = _tau_min(d2) * u(1.0, 1.5, n)
        v0, d1, d2 = (np.where(static, 0.0, a) for a in (v0, d1, d2))
        arc = _arc(_Speed(v0, d1, t1, tau1, d2, t2, tau2), self._times, self._now)

        s = (lane_start[:, col] + s0)[:, None] + arc
        valid = (s >= 0.0) & (s <= paths.length[:, None])
        owner = np.broadcast_to(np.arange(n)[:, None], s.shape)
        xy, tan = paths.at(owner, s)
        lateral = _wobble(n, prof.lateral_noise, rng, self._times)
        parked = np.where(rng.random(n) < 0.5, -1.0, 1.0) * u(0.3, 1.5, n)
        lateral[static] = parked[static, None]
        xy += lateral[..., None] * _normal(tan)
        if not valid[0].all():  # the AV is always observed: where its route ends, it stopped
            now = self.horizon.obs_steps - 1
            xy[0], valid[0], tan[0] = xy[0, now].copy(), True, tan[0, now]
        vel, heading = _velocity_heading(xy, tan)
        xy += rng.normal(0.0, prof.position_noise, xy.shape)
        xy, valid = np.round(xy[:, :num_steps], 4), valid[:, :num_steps]

        # Observation windows of the OTHERS: late starts, early ends, gaps.
        k = n - 1
        t = num_steps
        partial = u(0.0, 1.0, k) >= prof.full_track_prob
        first = np.where(partial & (u(0.0, 1.0, k) < 0.6), rng.integers(1, max(2, t - 2), k), 0)
        last = np.where(partial & (u(0.0, 1.0, k) < 0.6),
                        rng.integers(np.minimum(first + 3, t), t + 1), t)
        gap = (u(0.0, 1.0, k) < prof.gap_prob) & (last - first >= 8)
        g0 = rng.integers(first + 2, np.maximum(last - 4, first + 3))
        g1 = g0 + rng.integers(1, 5, k)
        steps = np.arange(t)
        seen = (steps >= first[:, None]) & (steps < last[:, None])
        seen &= ~(gap[:, None] & (steps >= g0[:, None]) & (steps < g1[:, None]))
        seen &= valid[1:]
        ok = seen.sum(axis=1) >= 2
        if ok.sum() < n_others:  # too few observed: drop the windows of some spares
            spare = ~ok & (valid[1:].sum(axis=1) >= 2)
            seen[spare], ok = valid[1:][spare], ok | spare
        kept = np.flatnonzero(ok)[:n_others] + 1
        valid[1:] = seen
        rows = np.concatenate([[0], kept])
        return xy[rows], valid[rows], vel[rows, :num_steps], heading[rows, :num_steps]

    # ---- scene ----------------------------------------------------------------------------

    def scene(self, seq_id: int, num_steps: int, rng: np.random.Generator,
              epoch: float | None = None, maneuver: Maneuver | None = None) -> SyntheticScene:
        """One sequence of `num_steps` steps (Argoverse v1: 50 train/val, 20 test).

        The AGENT's whole horizon is always simulated, so test scenes carry their true maneuver
        too; `maneuver` forces it (ValueError if the map cannot host it, see `available`).
        """
        total = self.horizon.total_steps
        if not 2 <= num_steps <= total:
            raise ValueError(f"num_steps must be in [2, {total}], got {num_steps}")
        if maneuver is None:
            maneuver = Maneuver(int(np.searchsorted(self._cum_weights, rng.random(),
                                                    side="right")))
        elif maneuver not in self.available:
            raise ValueError(f"map {self.map.source or self.map.city.value!r} cannot host a "
                             f"{Maneuver(maneuver).name} AGENT")
        maneuver = Maneuver(maneuver)
        agent_xy, agent_rows, agent_vel, agent_heading = self._agent(maneuver, rng)
        prof = self.profile
        n_others = int(rng.integers(prof.min_others, prof.max_others + 1))
        xy, valid, vel, heading = self._others(agent_xy[self.horizon.obs_steps - 1], n_others,
                                               num_steps, rng)
        start = 3.15e8 + rng.uniform(0.0, 1e6) if epoch is None else epoch
        timestamps = np.round(start + DT * np.arange(num_steps), 6)

        ids = [str(uuid.UUID(bytes=rng.bytes(16), version=4)) for _ in range(len(xy))]
        agent_id, ids[0] = ids[0], AV_TRACK_ID  # ids[i] names row i of xy (row 0 = AV)
        order = sorted(range(len(xy)), key=ids.__getitem__)
        track_ids = (agent_id,) + tuple(ids[i] for i in order)
        types = np.full(len(track_ids), ObjectType.OTHERS, dtype=np.int8)
        types[0] = ObjectType.AGENT
        types[1 + order.index(0)] = ObjectType.AV
        pos = np.concatenate([agent_xy[None, :num_steps], xy[order]])
        seen = np.concatenate([np.ones((1, num_steps), dtype=bool), valid[order]])
        row_track, row_step = np.nonzero(seen)
        seq = ForecastingSequence(
            seq_id=seq_id, city=self.map.city, source="", timestamps=timestamps,
            track_ids=track_ids, object_types=types, row_track=row_track.astype(np.int32),
            row_step=row_step.astype(np.int16), xy=pos[seen])
        lanes = tuple(dict.fromkeys(int(self.map.lane_ids[r]) for r in agent_rows))
        vel = np.concatenate([agent_vel[None, :num_steps], vel[order]])[seen]
        heading = np.concatenate([agent_heading[None, :num_steps], heading[order]])[seen]
        return SyntheticScene(sequence=seq, maneuver=maneuver, agent_lane_ids=lanes,
                              velocity=vel, heading=heading)
