"""Helpers for the test suite and the benchmarks — no pipeline stage imports this module.

- maps and sequences: `lane`, `tiny_map`, `make_sequence`, `random_city_map`, `random_sequence`
  (preprocessing tests and benchmarks), `four_way_intersection`, `straight_road` (hand-built maps
  independent of the synthetic road generator);
- `random_scene`: a random scene in the `collate` layout (model, pretext and evaluate tests, model
  benchmark);
- `reference_forward`: the published LaneGCN forward (per-scene loops, per-relation index_add,
  per-pair full context linear, one loop iteration per mode head, native GroupNorm) on the same
  modules as `SSLLanesNet` — the oracle of tests/test_model.py and the baseline of
  benchmarks/model_step.py. Its Att counts offsets for every scene (the published code skipped
  scenes without pairs).
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ssl_lanes.pipeline.constants import AV_TRACK_ID, TOTAL_STEPS
from ssl_lanes.pipeline.types import (
    City,
    CityMap,
    ForecastingSequence,
    LaneSegment,
    ObjectType,
    TurnDirection,
)
from ssl_lanes.train.batch import SceneBatch
from ssl_lanes.train.layers import GroupNorm1
from ssl_lanes.train.model import MapNet, SSLLanesNet

LANE_WIDTH = 3.8

# --- hand-built and random maps and sequences -------------------------------------------------


def lane(lane_id: int, points: list[tuple[float, float]], *, left: int | None = None,
         right: int | None = None, pre: tuple[int, ...] = (), suc: tuple[int, ...] = (),
         turn: TurnDirection = TurnDirection.NONE, intersection: bool = False,
         control: bool = False) -> LaneSegment:
    return LaneSegment(id=lane_id, centerline=np.array(points, dtype=np.float64),
                       has_traffic_control=control, turn_direction=turn,
                       is_intersection=intersection, l_neighbor_id=left, r_neighbor_id=right,
                       predecessors=pre, successors=suc)


def tiny_map() -> CityMap:
    """Eight lanes; in a scene at the origin heading +x, the scene frame equals the world frame.

    Rows: 0 A(10) eastbound y=0 · 1 F(60) far away, A's predecessor · 2 B(20) A's left, eastbound
    y=3.5, points staggered against A's · 3 C(30) A's successor, left neighbour D ·
    4 D(40) intersection connector B→E turning left · 5 E(50) D's successor, northbound ·
    6 G(70) isolated westbound · 7 H(80) isolated, crosses x = 100 (kept whole) ·
    8 I(90) centerline just outside y = −100 (only its hallucinated bbox overlaps the range).
    """
    segs = [
        lane(10, [(-10, 0), (-4, 0), (2, 0), (10, 0)], left=20, pre=(60,), suc=(30,)),
        lane(60, [(500, 500), (510, 500)], suc=(10,)),
        lane(20, [(-10, 3.5), (0, 3.5), (10, 3.5)], right=10, suc=(40,)),
        lane(30, [(10, 0), (16, 0), (19, 0)], left=40, pre=(10,)),
        lane(40, [(10, 3.5), (14, 4), (16.5, 7), (17.5, 10)], pre=(20,), suc=(50,),
             turn=TurnDirection.LEFT, intersection=True, control=True),
        lane(50, [(17.5, 10), (17.5, 20)], pre=(40,)),
        lane(70, [(20, -20), (0, -20)], turn=TurnDirection.RIGHT),
        lane(80, [(95, -30), (105, -30), (115, -30)]),
        lane(90, [(0, -101.5), (10, -101.5)]),
    ]
    return CityMap.from_segments(City.MIA, segs, source="tiny")


def make_sequence(tracks: list[tuple[str, ObjectType, np.ndarray, np.ndarray]], *,
                  num_steps: int = TOTAL_STEPS, seq_id: int = 1, source: str = "seq.csv",
                  city: City = City.MIA) -> ForecastingSequence:
    """Sequence from (track_id, type, steps, xy) tuples; the AGENT must come first."""
    row_track = np.concatenate([np.full(len(s), k, dtype=np.int32)
                                for k, (_, _, s, _) in enumerate(tracks)])
    return ForecastingSequence(
        seq_id=seq_id, city=city, source=source,
        timestamps=np.arange(num_steps) * 0.1 + 315_000_000.0,
        track_ids=tuple(t[0] for t in tracks),
        object_types=np.array([int(t[1]) for t in tracks], dtype=np.int8),
        row_track=row_track,
        row_step=np.concatenate([np.asarray(t[2], dtype=np.int16) for t in tracks]),
        xy=np.concatenate([np.asarray(t[3], dtype=np.float64).reshape(-1, 2) for t in tracks]),
    )


# --- random road networks ---------------------------------------------------------------------

def _curve(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, ctrl: np.ndarray,
           n: int) -> np.ndarray:
    """n points of the quadratic Bézier a → b with irregular spacing and a little noise."""
    t = np.sort(rng.uniform(0, 1, n))
    t[0], t[-1] = 0.0, 1.0
    t = t[:, None]
    pts = (1 - t) ** 2 * a + 2 * t * (1 - t) * ctrl + t ** 2 * b
    pts[1:-1] += rng.normal(0, 0.15, (n - 2, 2))
    return pts


def random_city_map(rng: np.random.Generator, n_streets: int = 4, block: float = 70.0,
                    max_lanes: int = 2, pieces: int = 1, points: tuple[int, int] = (10, 10),
                    turn_prob: float = 0.7, opposite_left: float = 0.5, drop_ref: float = 0.0,
                    single_point: float = 0.0, origin: tuple[float, float] = (0.0, 0.0)
                    ) -> CityMap:
    """A jittered street grid with 1..max_lanes lanes per direction and turn connectors.

    Each road between crossings is a chain of `pieces` lanes (staggered cuts per lane). Lanes
    have `points` (min, max) centerline points at irregular spacing, so neighbours'
    segments do not line up. `drop_ref` drops topology references at random (maps whose
    successors are not exactly the reversed predecessors); `single_point` makes a fraction of
    lanes one-point centerlines. Table rows are shuffled and ids random.
    """
    width = LANE_WIDTH
    coords = [np.arange(n_streets) * block + rng.uniform(-0.2, 0.2, n_streets) * block
              for _ in range(2)]  # coords[0]: y of horizontal streets, coords[1]: x of vertical
    n_lanes = rng.integers(1, max_lanes + 1, size=(2, n_streets))
    radius = max_lanes * width + 3.0
    segs: dict[tuple, list[dict]] = {}  # (axis, street, dir, lane, interval) -> lane chain
    next_id = itertools.count(int(rng.integers(1000, 10**6)))

    def direction(axis: int, d: int) -> np.ndarray:
        return np.array([d, 0.0]) if axis == 0 else np.array([0.0, d])

    def point(axis: int, street: int, d: int, ln: int, along: float) -> np.ndarray:
        t = direction(axis, d)
        right = np.array([t[1], -t[0]])
        centre = (np.array([along, coords[0][street]]) if axis == 0
                  else np.array([coords[1][street], along]))
        return centre + right * (ln + 0.5) * width

    def new_lane(pts: np.ndarray, **kw) -> dict:
        rec = dict(id=int(next(next_id)), pts=pts, pre=[], suc=[], left=None, right=None,
                   turn=TurnDirection.NONE, intersection=False, control=False)
        rec.update(kw)
        return rec

    for axis in (0, 1):
        cross = coords[1 - axis]
        starts = np.concatenate([[cross[0] - block / 2], cross + radius])
        ends = np.concatenate([cross - radius, [cross[-1] + block / 2]])
        for street in range(n_streets):
            for d in (1, -1):
                for ln in range(n_lanes[axis, street]):
                    for iv in range(n_streets + 1):
                        a, b = (starts[iv], ends[iv]) if d == 1 else (ends[iv], starts[iv])
                        cuts = np.sort(rng.uniform(0.2, 0.8, pieces - 1)) if pieces > 1 else []
                        bounds = a + (b - a) * np.concatenate([[0.0], cuts, [1.0]])
                        chain = []
                        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
                            pa, pb = point(axis, street, d, ln, lo), point(axis, street, d, ln, hi)
                            n = int(rng.integers(points[0], points[1] + 1))
                            bend = (pa + pb) / 2 + rng.normal(0, 0.4, 2)
                            chain.append(new_lane(_curve(rng, pa, pb, bend, n)))
                        for u, v in zip(chain[:-1], chain[1:], strict=True):
                            u["suc"].append(v["id"])
                            v["pre"].append(u["id"])
                        segs[(axis, street, d, ln, iv)] = chain
    # neighbours along each road interval, piece by piece
    for (axis, street, d, ln, iv), chain in segs.items():
        for p, rec in enumerate(chain):
            if ln > 0:
                rec["left"] = segs[(axis, street, d, ln - 1, iv)][p]["id"]
            elif rng.random() < opposite_left:
                rec["left"] = segs[(axis, street, -d, 0, iv)][pieces - 1 - p]["id"]
            if ln + 1 < n_lanes[axis, street]:
                rec["right"] = segs[(axis, street, d, ln + 1, iv)][p]["id"]

    connectors = []

    def link(src: dict, dst: dict, turn: TurnDirection) -> dict:
        a, b = src["pts"][-1], dst["pts"][0]
        ta, tb = src["pts"][-1] - src["pts"][-2], dst["pts"][1] - dst["pts"][0]
        if turn == TurnDirection.NONE:
            ctrl = (a + b) / 2
        else:  # intersection of the two tangent lines
            m = np.array([ta, -tb]).T
            s = np.linalg.solve(m, b - a)[0]
            ctrl = a + s * ta
        n = int(rng.integers(points[0], points[1] + 1))
        rec = new_lane(_curve(rng, a, b, ctrl, n), turn=turn, intersection=True,
                       control=bool(rng.random() < 0.5), pre=[src["id"]], suc=[dst["id"]])
        src["suc"].append(rec["id"])
        dst["pre"].append(rec["id"])
        connectors.append(rec)
        return rec

    for axis in (0, 1):
        for street in range(n_streets):
            nl = n_lanes[axis, street]
            for d in (1, -1):
                for k in range(n_streets):  # crossing with perpendicular street k
                    iv_in, iv_out = (k, k + 1) if d == 1 else (k + 1, k)
                    straight = [link(segs[(axis, street, d, ln, iv_in)][-1],
                                     segs[(axis, street, d, ln, iv_out)][0], TurnDirection.NONE)
                                for ln in range(nl)]
                    for ln, rec in enumerate(straight):
                        if ln > 0:
                            rec["left"] = straight[ln - 1]["id"]
                        if ln + 1 < nl:
                            rec["right"] = straight[ln + 1]["id"]
                    t = direction(axis, d)
                    for turn, out_dir in ((TurnDirection.LEFT, np.array([-t[1], t[0]])),
                                          (TurnDirection.RIGHT, np.array([t[1], -t[0]]))):
                        if rng.random() >= turn_prob:
                            continue
                        axis2 = 1 - axis
                        d2 = int(np.sign(out_dir[axis2]))
                        nl2 = n_lanes[axis2, k]
                        ln_in = 0 if turn == TurnDirection.LEFT else nl - 1
                        ln_out = 0 if turn == TurnDirection.LEFT else nl2 - 1
                        iv2 = street + 1 if d2 == 1 else street
                        link(segs[(axis, street, d, ln_in, iv_in)][-1],
                             segs[(axis2, k, d2, ln_out, iv2)][0], turn)

    records = [rec for chain in segs.values() for rec in chain] + connectors
    for rec in records:
        for key in ("pre", "suc"):
            rec[key] = [i for i in rec[key] if rng.random() >= drop_ref]
        if rng.random() < single_point:
            rec["pts"] = rec["pts"][:1]
    order = rng.permutation(len(records))
    off = np.asarray(origin, dtype=np.float64)
    lanes = [LaneSegment(id=r["id"], centerline=r["pts"] + off,
                         has_traffic_control=r["control"], turn_direction=r["turn"],
                         is_intersection=r["intersection"], l_neighbor_id=r["left"],
                         r_neighbor_id=r["right"], predecessors=tuple(r["pre"]),
                         successors=tuple(r["suc"]))
             for r in (records[i] for i in order)]
    return CityMap.from_segments(City.PIT, lanes, source="random")


def random_sequence(rng: np.random.Generator, city_map: CityMap, *, n_tracks: int = 30,
                    num_steps: int = TOTAL_STEPS, seq_id: int = 0,
                    spread: float = 120.0) -> ForecastingSequence:
    """A sequence whose AGENT drives along a random multi-point lane of the map; the other
    tracks start late, end early or have gaps, some outside the prediction range."""
    counts = np.diff(city_map.centerline_offsets)
    row = int(rng.choice(np.flatnonzero(counts >= 2)))
    cl = city_map.centerline(row)
    k = int(rng.integers(0, cl.shape[0] - 1))
    heading = cl[k + 1] - cl[k]
    heading = heading / max(np.linalg.norm(heading), 1e-9)
    speed = rng.uniform(2, 15)
    t = (np.arange(num_steps) - 19)[:, None] * 0.1
    agent = cl[k] + t * speed * heading + rng.normal(0, 0.02, (num_steps, 2))
    tracks = [("agent", ObjectType.AGENT, np.arange(num_steps), agent)]
    others = []
    for i in range(n_tracks - 1):
        start = cl[k] + rng.uniform(-spread, spread, 2)
        v = rng.normal(0, 5, 2)
        steps = np.arange(num_steps)
        lo, hi = sorted(rng.integers(0, num_steps + 1, size=2))
        if rng.random() < 0.5:
            lo, hi = min(lo, 10), max(hi, 20)
        steps = steps[lo:hi]
        if steps.size > 4 and rng.random() < 0.3:  # a gap
            g = int(rng.integers(1, steps.size - 1))
            steps = np.delete(steps, slice(g, g + int(rng.integers(1, 4))))
        if steps.size == 0:
            continue
        xy = start + (steps[:, None] - 19) * 0.1 * v
        tid = AV_TRACK_ID if i == 0 else f"{rng.integers(1 << 60):016x}-{i}"
        others.append((tid, ObjectType.AV if i == 0 else ObjectType.OTHERS, steps, xy))
    others.sort(key=lambda tr: tr[0])
    return make_sequence(tracks + others, num_steps=num_steps, seq_id=seq_id,
                         city=city_map.city, source=f"random/{seq_id}.csv")


# --- hand-built intersections and roads -------------------------------------------------------

#: Unit vectors of the four arms, counter-clockwise from east; arm a + 1 is a's left.
_ARMS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def _bezier(p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray,
            n: int = 10) -> np.ndarray:
    """Cubic Bézier from p0 (unit heading h0) to p3 (arriving with unit heading h3), n points."""
    arm = 0.39 * np.linalg.norm(p3 - p0)  # ≈ quarter circle for a 90° turn
    t = np.linspace(0.0, 1.0, n)[:, None]
    c1, c2 = p0 + arm * h0, p3 - arm * h3
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c1 + 3 * (1 - t) * t ** 2 * c2 + t ** 3 * p3


def four_way_intersection(city: City = City.PIT, *, arm_length: float = 120.0,
                          segment_length: float = 30.0, half_size: float = 15.0,
                          lanes: int = 2, lane_width: float = LANE_WIDTH) -> CityMap:
    """A signalised 4-way intersection centred at the origin, right-hand traffic.

    Each arm carries `lanes` incoming and `lanes` outgoing lanes (lane 0 next to the median), cut
    into `segment_length` segments of 10 points with left/right neighbours between parallel lanes
    (lane j - 1 is lane j's left). Intersection connectors: straight (lane j to lane j, NONE),
    right turns from the outermost lane, left turns from lane 0. Arm ends are dead ends.
    """
    n_seg = round(arm_length / segment_length)
    ids = iter(range(1000, 100_000))
    lane: dict[int, dict] = {}
    incoming: dict[tuple[int, int], list[int]] = {}  # (arm, j) -> segment ids, far to near
    outgoing: dict[tuple[int, int], list[int]] = {}  # (arm, j) -> segment ids, near to far

    def add(centerline: np.ndarray, **attrs: object) -> int:
        i = next(ids)
        lane[i] = {"centerline": centerline, "pre": [], "suc": [], "left": None, "right": None,
                   "turn": TurnDirection.NONE, "inter": False, **attrs}
        return i

    for a, u in enumerate(_ARMS):
        n = np.array([-u[1], u[0]])
        for j in range(lanes):
            off = (j + 0.5) * lane_width
            far = half_size + arm_length - segment_length * np.arange(n_seg + 1)
            incoming[a, j] = [add(np.linspace(far[k] * u + off * n, far[k + 1] * u + off * n, 10))
                              for k in range(n_seg)]
            near = far[::-1]
            outgoing[a, j] = [add(np.linspace(near[k] * u - off * n, near[k + 1] * u - off * n, 10))
                              for k in range(n_seg)]
    for chains in (incoming, outgoing):
        for (a, j), chain in chains.items():
            for k, i in enumerate(chain):
                if k + 1 < len(chain):
                    lane[i]["suc"].append(chain[k + 1])
                    lane[chain[k + 1]]["pre"].append(i)
                if j > 0:
                    lane[i]["left"] = chains[a, j - 1][k]
                if j + 1 < lanes:
                    lane[i]["right"] = chains[a, j + 1][k]

    def connect(src: int, dst: int, turn: TurnDirection) -> None:
        s, d = lane[src]["centerline"], lane[dst]["centerline"]
        h0 = (s[-1] - s[-2]) / np.linalg.norm(s[-1] - s[-2])
        h3 = (d[1] - d[0]) / np.linalg.norm(d[1] - d[0])
        c = _bezier(s[-1], h0, d[0], h3)
        i = add(c, turn=turn, inter=True, pre=[src], suc=[dst])
        lane[src]["suc"].append(i)
        lane[dst]["pre"].append(i)

    for a in range(4):
        for j in range(lanes):
            connect(incoming[a, j][-1], outgoing[(a + 2) % 4, j][0], TurnDirection.NONE)
        connect(incoming[a, lanes - 1][-1], outgoing[(a + 1) % 4, lanes - 1][0],
                TurnDirection.RIGHT)
        connect(incoming[a, 0][-1], outgoing[(a + 3) % 4, 0][0], TurnDirection.LEFT)

    segments = [
        LaneSegment(id=i, centerline=v["centerline"], has_traffic_control=v["inter"],
                    turn_direction=v["turn"], is_intersection=v["inter"],
                    l_neighbor_id=v["left"], r_neighbor_id=v["right"],
                    predecessors=tuple(sorted(v["pre"])), successors=tuple(sorted(v["suc"])))
        for i, v in lane.items()
    ]
    return CityMap.from_segments(city, segments, source="four_way_intersection")


def straight_road(city: City = City.MIA, *, length: float = 240.0, segment_length: float = 40.0,
                  lanes: int = 2, lane_width: float = LANE_WIDTH) -> CityMap:
    """A straight one-way road along +x with `lanes` parallel lanes: no intersections, no turns."""
    n_seg = round(length / segment_length)
    lane_id = [[1 + j * n_seg + k for k in range(n_seg)] for j in range(lanes)]
    segments = []
    for j in range(lanes):
        y = -(j + 0.5) * lane_width  # lane 0 is the leftmost
        for k in range(n_seg):
            x0 = k * segment_length
            segments.append(LaneSegment(
                id=lane_id[j][k],
                centerline=np.linspace([x0, y], [x0 + segment_length, y], 10),
                has_traffic_control=False, turn_direction=TurnDirection.NONE,
                is_intersection=False,
                l_neighbor_id=lane_id[j - 1][k] if j > 0 else None,
                r_neighbor_id=lane_id[j + 1][k] if j + 1 < lanes else None,
                predecessors=(lane_id[j][k - 1],) if k > 0 else (),
                successors=(lane_id[j][k + 1],) if k + 1 < n_seg else ()))
    return CityMap.from_segments(city, segments, source="straight_road")


# --- random scenes in the collate layout ------------------------------------------------------


def random_scene(rng: np.random.Generator, num_lanes: int = 8, num_actors: int = 4,
                 nodes_per_lane: int = 9, num_scales: int = 6, extent: float = 100.0,
                 with_future: bool = True) -> dict[str, np.ndarray]:
    """A random scene in the `collate` layout, for tests and benchmarks (not a realistic map).

    Lanes are gently curved chains of `nodes_per_lane` segments placed uniformly in the square
    ±`extent`; each lane has 0–2 random successor lanes; pre/suc are dilated to hop counts
    1, 2, 4, … like the real shards; about 40 % of the nodes get a left and a right neighbour.
    Actors start near random lane nodes (anywhere if there is none) with contiguous histories
    and futures of random length.
    """
    k = nodes_per_lane
    start = rng.uniform(-extent, extent, (num_lanes, 1, 2))
    heading = rng.uniform(-np.pi, np.pi, (num_lanes, 1)) + np.cumsum(
        rng.normal(0.0, 0.05, (num_lanes, k)), axis=1)
    step = rng.uniform(1.5, 3.5, (num_lanes, 1, 1)) * np.stack([np.cos(heading),
                                                                 np.sin(heading)], -1)
    points = np.concatenate([start, start + np.cumsum(step, axis=1)], axis=1)
    n = num_lanes * k
    node_ctrs = ((points[:, 1:] + points[:, :-1]) / 2).reshape(n, 2)
    node_feats = step.reshape(n, 2)

    first = np.arange(num_lanes) * k
    within = np.arange(n).reshape(num_lanes, k)
    src = [within[:, 1:].ravel()]  # suc: u = node, v = next node (u receives from v)
    dst = [within[:, :-1].ravel()]
    num_suc = rng.choice(3, num_lanes, p=[0.15, 0.65, 0.2]) * (num_lanes > 1)
    lane = np.repeat(np.arange(num_lanes), num_suc)
    nxt = (lane + rng.integers(1, max(num_lanes, 2), lane.shape[0])) % max(num_lanes, 1)
    dst.append(first[lane] + k - 1)
    src.append(first[nxt])
    a = sp.csr_matrix((np.ones(sum(x.size for x in src)), (np.concatenate(dst),
                                                           np.concatenate(src))), shape=(n, n))
    a.data[:] = 1.0
    scene: dict[str, np.ndarray] = {}
    for s in range(num_scales):
        coo = a.tocoo()
        suc = np.stack([coo.row, coo.col], 1).astype(np.int32)
        scene[f"suc_{s}"] = suc
        scene[f"pre_{s}"] = suc[:, ::-1].copy()
        a = a @ a
        a.data[:] = 1.0
    for side in ("left", "right"):
        u = np.flatnonzero(rng.random(n) < 0.4)
        scene[side] = np.stack([u, rng.integers(0, max(n, 1), u.size)], 1).astype(np.int32)

    hist = rng.integers(1, 21, num_actors)
    feats = np.zeros((num_actors, 20, 3), np.float32)
    steps = np.arange(20)
    valid = steps >= 20 - hist[:, None]
    vel = rng.normal([1.0, 0.0], 0.5, (num_actors, 1, 2))
    feats[..., :2] = (vel + rng.normal(0.0, 0.1, (num_actors, 20, 2))) * valid[..., None]
    feats[np.arange(num_actors), 20 - hist, :2] = 0.0
    feats[..., 2] = valid
    near = (node_ctrs[rng.integers(0, n, num_actors)] if n
            else rng.uniform(-extent, extent, (num_actors, 2)))
    ctrs = near + rng.normal(0.0, 1.0, (num_actors, 2))
    scene.update(
        feats=feats,
        ctrs=ctrs.astype(np.float32),
        node_ctrs=node_ctrs.astype(np.float32),
        node_feats=node_feats.astype(np.float32),
        turn=np.eye(3, 2, dtype=np.float32)[rng.integers(0, 3, n)],
        control=rng.random(n) < 0.2,
        intersect=rng.random(n) < 0.2,
        lane_idcs=np.repeat(np.arange(num_lanes), k),
    )
    if with_future:
        fut = ctrs[:, None, :] + np.cumsum(vel + rng.normal(0.0, 0.2, (num_actors, 30, 2)), 1)
        scene["future"] = fut.astype(np.float32)
        scene["future_valid"] = np.arange(30) < rng.integers(1, 31, num_actors)[:, None]
    return scene


# --- reference: the published LaneGCN forward -------------------------------------------------


@contextlib.contextmanager
def native_group_norm() -> Iterator[None]:
    """Run GroupNorm1 through nn.GroupNorm's own forward (F.group_norm) inside the block."""
    fast = GroupNorm1.forward
    GroupNorm1.forward = nn.GroupNorm.forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        GroupNorm1.forward = fast  # type: ignore[method-assign]


def _split(x: Tensor, offsets: Tensor) -> list[Tensor]:
    return list(torch.split(x, torch.diff(offsets).tolist()))


def reference_pairs(agt_ctrs: list[Tensor], ctx_ctrs: list[Tensor],
                    dist_th: float) -> tuple[Tensor, Tensor]:
    hi, wi = [], []
    hi_count = wi_count = 0
    for a, c in zip(agt_ctrs, ctx_ctrs, strict=True):
        dist = torch.sqrt(((a.view(-1, 1, 2) - c.view(1, -1, 2)) ** 2).sum(2))
        idcs = torch.nonzero(dist <= dist_th, as_tuple=False)
        hi.append(idcs[:, 0] + hi_count)
        wi.append(idcs[:, 1] + wi_count)
        hi_count += len(a)
        wi_count += len(c)
    return torch.cat(hi), torch.cat(wi)


def reference_att(att: nn.Module, agts: Tensor, agt_ctrs: list[Tensor], ctx: Tensor,
                  ctx_ctrs: list[Tensor], dist_th: float) -> Tensor:
    hi, wi = reference_pairs(agt_ctrs, ctx_ctrs, dist_th)
    dist = att.dist(torch.cat(agt_ctrs)[hi] - torch.cat(ctx_ctrs)[wi])
    query = att.query(agts[hi])
    msg = att.ctx(torch.cat((dist, query, ctx[wi]), 1))
    out = att.agt(agts).index_add(0, hi, msg)
    out = att.linear(F.relu(att.norm(out)))
    return F.relu(out + agts)


def reference_map_net(net: MapNet, batch: SceneBatch, ctrs: Tensor, feats: Tensor) -> Tensor:
    feat = F.relu(net.input(ctrs) + net.seg(feats))
    res = feat
    edges = {**{f"pre{s}": e for s, e in enumerate(batch.pre)},
             **{f"suc{s}": e for s, e in enumerate(batch.suc)},
             "left": batch.left, "right": batch.right}
    for i in range(len(net.fuse["ctr"])):
        temp = net.fuse["ctr"][i](feat)
        for key, e in edges.items():
            temp = temp.index_add(0, e[:, 0], net.fuse[key][i](feat[e[:, 1]]))
        feat = net.fuse["ctr2"][i](F.relu(net.fuse["norm"][i](temp)))
        feat = F.relu(feat + res)
        res = feat
    return feat


def reference_forward(model: SSLLanesNet, batch: SceneBatch) -> dict[str, Tensor]:
    cfg = model.config
    with native_group_norm():
        actors = model.actor_net(batch.actor_feats)
        nodes = reference_map_net(model.map_net, batch, batch.node_ctrs, batch.node_feats)
        actor_ctrs = _split(batch.actor_ctrs, batch.actor_offsets)
        node_ctrs = _split(batch.node_ctrs, batch.node_offsets)
        for att in model.m2a.att:
            actors = reference_att(att, actors, actor_ctrs, nodes, node_ctrs, cfg.m2a_dist)
        for att in model.a2a.att:
            actors = reference_att(att, actors, actor_ctrs, actors, actor_ctrs, cfg.a2a_dist)
        pred = model.pred_net
        reg = torch.stack([head(actors) for head in pred.pred], 1)
        reg = reg.view(reg.shape[0], reg.shape[1], -1, 2) + batch.actor_ctrs[:, None, None]
        ad, n, m = pred.att_dest, actors.shape[1], reg.shape[1]
        dist = ad.dist((batch.actor_ctrs.unsqueeze(1) - reg[:, :, -1].detach()).view(-1, 2))
        feats = ad.agt(torch.cat((dist, actors.unsqueeze(1).repeat(1, m, 1).view(-1, n)), 1))
        cls = pred.cls(feats).view(-1, m)
    cls, order = cls.sort(1, descending=True)
    rows = torch.arange(len(order)).view(-1, 1).repeat(1, m).view(-1)
    reg = reg[rows, order.view(-1)].view(cls.shape[0], m, -1, 2)
    return {"reg": reg, "cls": cls, "actor_feat": actors, "node_feat": nodes}


def synthetic_shards(root: Path, shards: Path, seed: int, counts: dict[str, int],
                     splits: tuple[str, ...] = ("train", "val"), **preprocess: object) -> Path:
    """A tiny synthetic Argoverse v1 root at `root` and its shards for `splits` under `shards`
    (one process each; `preprocess` overrides PreprocessParams fields). Returns `shards`."""
    from ssl_lanes.params import PreprocessParams
    from ssl_lanes.pipeline.preprocess.stage import preprocess_split
    from ssl_lanes.pipeline.synth.dataset import generate_dataset

    generate_dataset(root, profile="tiny", seed=seed, counts=counts, workers=1)
    params = PreprocessParams(out=str(shards), **preprocess)
    for split in splits:
        preprocess_split(root, split, params, workers=1, progress=False)
    return shards
