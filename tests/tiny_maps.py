"""Hand-built and random test maps and sequences for the preprocessing tests and benchmark."""

from __future__ import annotations

import itertools

import numpy as np

from ssl_lanes.pipeline.constants import AV_TRACK_ID, TOTAL_STEPS
from ssl_lanes.pipeline.types import (
    City,
    CityMap,
    ForecastingSequence,
    LaneSegment,
    ObjectType,
    TurnDirection,
)

LANE_WIDTH = 3.8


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
