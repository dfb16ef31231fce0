"""Hand-built vector maps for tests that must not depend on the synthetic road generator."""

from __future__ import annotations

import numpy as np

from ssl_lanes.pipeline.types import City, CityMap, LaneSegment, TurnDirection

LANE_WIDTH = 3.8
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
