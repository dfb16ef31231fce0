"""Synthetic MIA / PIT lane graphs: Argoverse conventions, topology, geometry, variety, density."""

from __future__ import annotations

import typing
from collections.abc import Sequence
from dataclasses import fields

import numpy as np
import pytest
from scipy.spatial import cKDTree

from ssl_lanes.params import SynthProfileName
from ssl_lanes.pipeline.synth.profiles import PROFILES
from ssl_lanes.pipeline.synth.roads import RoadProfile, generate_city
from ssl_lanes.pipeline.types import City, CityMap, LaneSegment, TurnDirection

Maps = dict[City, list[LaneSegment]]


@pytest.fixture(scope="module")
def tiny() -> Maps:
    return {c: generate_city(c, PROFILES["tiny"].roads, np.random.default_rng(0)) for c in City}


@pytest.fixture(scope="module")
def medium() -> Maps:
    """Big enough for every feature to appear, small enough to check pairwise quickly."""
    prof = RoadProfile(extent_m=800.0, density=0.8)
    return {c: generate_city(c, prof, np.random.default_rng(7)) for c in City}


@pytest.fixture(scope="module", params=["tiny", "medium"])
def maps(request: pytest.FixtureRequest) -> Maps:
    return request.getfixturevalue(request.param)


def _by_id(segs: Sequence[LaneSegment]) -> dict[int, LaneSegment]:
    return {s.id: s for s in segs}


def _heading(v: np.ndarray) -> np.ndarray:
    return np.arctan2(v[..., 1], v[..., 0])


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _total_turn(c: np.ndarray) -> float:
    """Signed heading change along a centerline (sum of wrapped chord-to-chord changes)."""
    return float(_wrap(np.diff(_heading(np.diff(c, axis=0)))).sum())


def _lateral(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Signed lateral offsets (+ = left of a) of polyline b, seen from those points of a whose
    nearest point on b is not beyond one of b's ends."""
    d = b[1:] - b[:-1]
    out = []
    for k in range(len(a)):
        t = a[min(k + 1, len(a) - 1)] - a[max(k - 1, 0)]
        t = t / np.linalg.norm(t)
        u = np.einsum("ij,ij->i", a[k] - b[:-1], d) / np.einsum("ij,ij->i", d, d)
        foot = b[:-1] + np.clip(u, 0.0, 1.0)[:, None] * d
        j = int(np.argmin(np.linalg.norm(foot - a[k], axis=1)))
        if (j == 0 and u[0] < 0.0) or (j == len(d) - 1 and u[-1] > 1.0):
            continue
        q = foot[j] - a[k]
        out.append(t[0] * q[1] - t[1] * q[0])
    return np.array(out)


# ----------------------------------------------------------------------------- API, determinism


def test_profiles() -> None:
    assert tuple(PROFILES) == typing.get_args(SynthProfileName)  # one table, the params' names
    tiny, default, dense = (PROFILES[n].roads for n in ("tiny", "default", "dense"))
    assert tiny.extent_m < default.extent_m < dense.extent_m
    assert 1000.0 <= default.extent_m <= 1500.0 and dense.extent_m >= 1500.0
    assert tiny.density > 0 and default.density < dense.density
    with pytest.raises(ValueError, match="density"):
        RoadProfile(extent_m=1000.0, density=3.0)
    with pytest.raises(ValueError, match="too small"):
        RoadProfile(extent_m=150.0, density=1.0)


def _equal(a: list[LaneSegment], b: list[LaneSegment]) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        for f in fields(LaneSegment):
            u, v = getattr(x, f.name), getattr(y, f.name)
            same = np.array_equal(u, v) if f.name == "centerline" else u == v
            if not same:
                return False
    return True


@pytest.mark.parametrize("city", list(City))
def test_deterministic(city: City) -> None:
    prof = PROFILES["tiny"].roads
    a = generate_city(city, prof, np.random.default_rng(3))
    b = generate_city(city, prof, np.random.default_rng(3))
    c = generate_city(city, prof, np.random.default_rng(4))
    assert _equal(a, b)
    assert not _equal(a, c)


@pytest.mark.parametrize("city", list(City))
def test_tiny_is_small(city: City) -> None:
    """(Its generation time is a figure of benchmarks/synth_city.py, not a test.)"""
    segs = generate_city(city, PROFILES["tiny"].roads, np.random.default_rng(0))
    assert 50 < len(segs) < 2000
    assert sum(s.is_intersection for s in segs) > 0


# ----------------------------------------------------------------------------- invariants
# Each check takes one city's segments; the tests run them on the fixture maps and on more seeds.


def _check_format(segs: list[LaneSegment]) -> None:
    ids = [s.id for s in segs]
    assert len(set(ids)) == len(ids)
    assert all(isinstance(i, int) and i > 0 for i in ids)
    for s in segs:
        c = s.centerline
        assert c.shape == (10, 2) and c.dtype == np.float64 and np.isfinite(c).all()
        assert not c.flags.writeable  # shared, read-only views
        assert np.linalg.norm(np.diff(c, axis=0), axis=1).min() > 0.05, s.id
    length = np.array([np.linalg.norm(np.diff(s.centerline, axis=0), axis=1).sum()
                       for s in segs if not s.is_intersection])
    assert 3.0 <= length.min() and length.max() <= 70.0
    assert 5.0 <= np.percentile(length, 5) and np.percentile(length, 95) <= 45.0
    assert 10.0 <= np.median(length) <= 30.0


def _check_links(segs: list[LaneSegment]) -> None:
    """pre/suc mirror each other, are continuous, and lanes only start / end on the boundary."""
    by = _by_id(segs)
    pairs_suc = {(s.id, q) for s in segs for q in s.successors}
    pairs_pre = {(p, s.id) for s in segs for p in s.predecessors}
    assert pairs_suc == pairs_pre
    for a, b in pairs_suc:
        assert a != b
        gap = np.linalg.norm(by[a].centerline[-1] - by[b].centerline[0])
        assert gap < 0.1, (a, b, gap)
    pts = np.concatenate([s.centerline for s in segs])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    for s in segs:
        for p, linked in ((s.centerline[0], s.predecessors), (s.centerline[-1], s.successors)):
            if not linked:
                assert not s.is_intersection
                assert min(np.abs(p - lo).min(), np.abs(p - hi).min()) < 0.5, s.id


def _check_connectors(segs: list[LaneSegment]) -> None:
    by = _by_id(segs)
    conns = [s for s in segs if s.is_intersection]
    assert conns
    assert len({(c.predecessors, c.successors) for c in conns}) == len(conns)
    for c in conns:
        assert c.predecessors and c.successors
        assert not any(by[i].is_intersection for i in (*c.predecessors, *c.successors))
        assert c.l_neighbor_id is None and c.r_neighbor_id is None
        length = np.linalg.norm(np.diff(c.centerline, axis=0), axis=1).sum()
        assert length > 2.0
        turning = np.abs(_wrap(np.diff(_heading(np.diff(c.centerline, axis=0))))).sum()
        assert turning < np.deg2rad(170.0), c.id  # no loops / U-turns


def _check_turn_labels(segs: list[LaneSegment]) -> None:
    for s in segs:
        if not s.is_intersection:
            assert s.turn_direction is TurnDirection.NONE
            continue
        d = np.rad2deg(_total_turn(s.centerline))
        if s.turn_direction is TurnDirection.LEFT:
            assert d > 10.0, (s.id, d)
        elif s.turn_direction is TurnDirection.RIGHT:
            assert d < -10.0, (s.id, d)
        else:
            assert abs(d) < 45.0, (s.id, d)


def _check_neighbours(segs: list[LaneSegment]) -> int:
    """Neighbours are mutual, same-direction, 3.4–3.9 m away on the named side; returns #links."""
    by = _by_id(segs)
    n_links = 0
    for s in segs:
        for nid, side in ((s.l_neighbor_id, +1.0), (s.r_neighbor_id, -1.0)):
            if nid is None:
                continue
            n = by[nid]
            assert (n.r_neighbor_id if side > 0 else n.l_neighbor_id) == s.id
            h = _wrap(_heading(s.centerline[-1] - s.centerline[0])
                      - _heading(n.centerline[-1] - n.centerline[0]))
            assert abs(h) < np.pi / 4, (s.id, nid)
            lat = _lateral(s.centerline, n.centerline) * side
            assert lat.size > 0, (s.id, nid)
            assert lat.min() > 3.4 and lat.max() < 3.9, (s.id, nid, lat)
            n_links += 1
    return n_links


def _approach_groups(segs: list[LaneSegment]) -> list[list[LaneSegment]]:
    """Approach lanes (road lanes feeding connectors) grouped by junction arm, inner -> outer."""
    by = _by_id(segs)
    app = [s for s in segs if not s.is_intersection
           and any(by[q].is_intersection for q in s.successors)]
    end = np.array([s.centerline[-1] for s in app])
    h = np.array([s.centerline[-1] - s.centerline[-2] for s in app])
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    tree = cKDTree(end)
    groups, done = [], set()
    for i in range(len(app)):
        if i in done:
            continue
        near = [j for j in tree.query_ball_point(end[i], 15.0)
                if abs(_wrap(_heading(h[j]) - _heading(h[i]))) < np.deg2rad(10)
                and abs(np.dot(end[j] - end[i], h[i])) < 1.0]
        lat = [h[i, 0] * (end[j] - end[i])[1] - h[i, 1] * (end[j] - end[i])[0] for j in near]
        done.update(near)
        groups.append([app[near[k]] for k in np.argsort(lat)[::-1]])
    return groups


def _check_turn_lanes(segs: list[LaneSegment]) -> tuple[int, int]:
    """At arms with a straight exit every approach lane goes straight, left turns leave from the
    innermost lane only and right turns from the outermost only; a connector's traffic control
    equals that of its approach lane. Returns the numbers of arms checked and of those with
    several approach lanes (where the innermost/outermost rules say something)."""
    by = _by_id(segs)
    n_checked = n_multi = 0
    for group in _approach_groups(segs):
        moves = [[by[q] for q in s.successors if by[q].is_intersection] for s in group]
        for s, ms in zip(group, moves, strict=True):
            assert {c.has_traffic_control for c in ms} == {s.has_traffic_control}
        turns = [{c.turn_direction for c in ms} for ms in moves]
        if not any(TurnDirection.NONE in t for t in turns):
            continue
        n_checked += 1
        n_multi += len(group) > 1
        assert all(TurnDirection.NONE in t for t in turns)
        assert all(TurnDirection.LEFT not in t for t in turns[1:])
        assert all(TurnDirection.RIGHT not in t for t in turns[:-1])
    return n_checked, n_multi


def test_format_and_ids(maps: Maps) -> None:
    for segs in maps.values():
        _check_format(segs)


def test_pre_suc_mirror_continuity_and_ends(maps: Maps) -> None:
    for segs in maps.values():
        _check_links(segs)


def test_connectors_join_road_lanes(maps: Maps) -> None:
    for segs in maps.values():
        _check_connectors(segs)


def test_turn_direction_matches_heading_change(maps: Maps) -> None:
    for segs in maps.values():
        _check_turn_labels(segs)


def test_neighbours_same_direction_mutual_and_offset(maps: Maps) -> None:
    for segs in maps.values():
        assert _check_neighbours(segs) > 0.2 * len(segs)


def test_turn_lanes_and_traffic_control(maps: Maps) -> None:
    for segs in maps.values():
        arms, multi = _check_turn_lanes(segs)
        assert arms >= 5 and multi >= 1


@pytest.mark.parametrize("seed", range(1, 7))
def test_invariants_hold_for_other_seeds(seed: int) -> None:
    multi_lane = 0
    for city in City:
        segs = generate_city(city, PROFILES["tiny"].roads, np.random.default_rng(seed))
        for check in (_check_format, _check_links, _check_connectors, _check_turn_labels,
                      _check_neighbours):
            check(segs)
        # The turn rules must have been applied, not passed vacuously: every tiny city of seeds
        # 1–6 has at least 4 arms with a straight exit (seed 6 MIA: 4, all single-lane) ...
        arms, multi = _check_turn_lanes(segs)
        assert arms >= 4, (city, arms)
        multi_lane += multi
    assert multi_lane >= 4  # ... and both cities together several multi-lane ones (fewest: 8)


def test_city_map_resolves_everything(maps: Maps) -> None:
    for city, segs in maps.items():
        cm = CityMap.from_segments(city, segs)
        assert cm.num_lanes == len(segs)
        assert len(cm.pre_rows) == sum(len(s.predecessors) for s in segs)
        assert len(cm.suc_rows) == sum(len(s.successors) for s in segs)
        assert ((cm.left >= 0) == np.array([s.l_neighbor_id is not None for s in segs])).all()
        assert ((cm.right >= 0) == np.array([s.r_neighbor_id is not None for s in segs])).all()


# ----------------------------------------------------------------------------- variety


def test_tiny_has_every_movement_and_control(tiny: Maps) -> None:
    for segs in tiny.values():
        conns = [s for s in segs if s.is_intersection]
        assert {c.turn_direction for c in conns} == set(TurnDirection)
        assert {c.has_traffic_control for c in conns} == {True, False}
        assert any(s.l_neighbor_id is not None for s in segs)


def test_variety(medium: Maps) -> None:
    for segs in medium.values():
        by = _by_id(segs)
        conns = [s for s in segs if s.is_intersection]
        assert {c.turn_direction for c in conns} == set(TurnDirection)
        assert {c.has_traffic_control for c in conns} == {True, False}
        road = [s for s in segs if not s.is_intersection]
        splits = [s for s in road
                  if sum(not by[q].is_intersection for q in s.successors) >= 2]
        merges = [s for s in road
                  if sum(not by[p].is_intersection for p in s.predecessors) >= 2]
        assert splits and merges
        lane_counts = {len(g) for g in _approach_groups(segs)}
        assert {1, 2, 3} <= lane_counts


def _node_mids(c: np.ndarray) -> np.ndarray:
    return 0.5 * (c[1:] + c[:-1])


def test_neighbour_segments_are_staggered(medium: Maps) -> None:
    """Segment boundaries and point spacing of neighbours must not line up: the nearest node
    centre of the neighbour is not straight across (distance ≠ lane width), boundaries are
    shifted along the road and the point spacing differs."""
    for segs in medium.values():
        by = _by_id(segs)
        pairs = [(s, by[s.l_neighbor_id]) for s in segs if s.l_neighbor_id is not None]
        misaligned = shifted = spacing_differs = 0
        for s, n in pairs:
            a, b = _node_mids(s.centerline), _node_mids(n.centerline)
            d = np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)
            width = np.median(np.abs(_lateral(s.centerline, n.centerline)))
            along = np.sqrt(np.maximum(d * d - width * width, 0.0))
            misaligned += bool(along.max() > 0.5)
            h = s.centerline[1] - s.centerline[0]
            shifted += bool(abs(np.dot(n.centerline[0] - s.centerline[0], h)) > np.linalg.norm(h))
            step_a = np.linalg.norm(np.diff(s.centerline, axis=0), axis=1).mean()
            step_b = np.linalg.norm(np.diff(n.centerline, axis=0), axis=1).mean()
            spacing_differs += bool(abs(step_a - step_b) > 0.1 * min(step_a, step_b))
        assert misaligned > 0.7 * len(pairs)
        assert shifted > 0.5 * len(pairs)
        assert spacing_differs > 0.3 * len(pairs)


def _headings(segs: list[LaneSegment]) -> tuple[np.ndarray, np.ndarray]:
    c = np.stack([s.centerline for s in segs if not s.is_intersection])
    d = np.diff(c, axis=1).reshape(-1, 2)
    return _heading(d), np.linalg.norm(d, axis=1)


def test_cities_differ(medium: Maps) -> None:
    """MIA's road headings cluster on two perpendicular axes; PIT's roads curve every way."""
    r4 = {}
    for city, segs in medium.items():
        theta, w = _headings(segs)
        r4[city] = abs(np.sum(w * np.exp(4j * theta)) / w.sum())
    assert r4[City.MIA] > 0.95
    assert r4[City.PIT] < 0.5
    curved = {c: np.mean([abs(_total_turn(s.centerline)) > np.deg2rad(3.0)
                          for s in segs if not s.is_intersection])
              for c, segs in medium.items()}
    assert curved[City.PIT] > 0.2
    assert curved[City.MIA] < 0.1  # only the tapers of extra lanes bend


# ----------------------------------------------------------------------------- density


def _node_density(city: City, segs: list[LaneSegment], rng: np.random.Generator,
                  n: int = 80) -> np.ndarray:
    """Lane nodes within ±100 m of the midpoints of random junction approach lanes away from the
    city boundary (the reference's 200 m query around an agent near an intersection)."""
    cm = CityMap.from_segments(city, segs)
    by = _by_id(segs)
    app = np.array([s.centerline.mean(axis=0) for s in segs if not s.is_intersection
                    and any(by[q].is_intersection for q in s.successors)])
    lo = cm.centerline_points.min(axis=0) + 100.0
    hi = cm.centerline_points.max(axis=0) - 100.0
    app = app[np.all((app > lo) & (app < hi), axis=1)]
    pts = app[rng.choice(len(app), size=min(n, len(app)), replace=False)]
    nodes = np.diff(cm.centerline_offsets) - 1
    return np.array([nodes[cm.rows_near(x, y, 100.0)].sum() for x, y in pts])


@pytest.mark.parametrize("city", list(City))
def test_dense_profile_has_argoverse_density(city: City) -> None:
    segs = generate_city(city, PROFILES["dense"].roads, np.random.default_rng(0))
    counts = _node_density(city, segs, np.random.default_rng(1))
    assert 1000 <= counts.mean() <= 1500, counts.mean()


@pytest.mark.parametrize("city", list(City))
def test_default_profile_is_moderate(city: City) -> None:
    segs = generate_city(city, PROFILES["default"].roads, np.random.default_rng(0))
    counts = _node_density(city, segs, np.random.default_rng(1))
    assert 400 <= counts.mean() <= 750, counts.mean()
