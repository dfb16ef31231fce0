"""Synthetic traffic (synth/traffic.py) on hand-built maps: format, kinematics, maneuvers."""

from __future__ import annotations

import uuid
from dataclasses import replace

import numpy as np
import pytest

from ssl_lanes.pipeline.constants import AV_TRACK_ID, OBS_STEPS, TOTAL_STEPS
from ssl_lanes.pipeline.synth.profiles import PROFILES
from ssl_lanes.pipeline.synth.roads import generate_city
from ssl_lanes.pipeline.synth.traffic import TrafficGenerator, TrafficProfile
from ssl_lanes.pipeline.types import City, CityMap, Maneuver, ObjectType, TurnDirection
from ssl_lanes.testing import LANE_WIDTH, four_way_intersection, straight_road

LONGITUDINAL = (Maneuver.MAINTAIN_SPEED, Maneuver.ACCELERATE, Maneuver.DECELERATE)
N_FORCED = 60


@pytest.fixture(scope="module")
def city_map() -> CityMap:
    return four_way_intersection()


@pytest.fixture(scope="module")
def generator(city_map: CityMap) -> TrafficGenerator:
    return TrafficGenerator(city_map, PROFILES["dense"].traffic)


@pytest.fixture(scope="module")
def random_scenes(generator: TrafficGenerator) -> list:
    rng = np.random.default_rng(11)
    return [generator.scene(i, TOTAL_STEPS, rng) for i in range(60)]


@pytest.fixture(scope="module")
def forced(generator: TrafficGenerator) -> dict:
    rng = np.random.default_rng(12)
    return {m: [generator.scene(i, TOTAL_STEPS, rng, maneuver=m) for i in range(N_FORCED)]
            for m in Maneuver}


def agent_track(scene) -> np.ndarray:
    steps, xy = scene.sequence.track_xy(0)
    assert np.array_equal(steps, np.arange(scene.sequence.num_steps))
    return xy


def to_scene_frame(xy: np.ndarray) -> np.ndarray:
    """docs/format.md#scene-frame: origin = step 19, v = p18 - p19, theta = pi - atan2(v)."""
    orig = xy[OBS_STEPS - 1]
    v = xy[OBS_STEPS - 2] - orig
    theta = np.pi - np.arctan2(v[1], v[0])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return (xy - orig) @ rot.T


def endpoint_angle_deg(xy: np.ndarray) -> float:
    x, y = to_scene_frame(xy)[-1]
    return float(np.degrees(np.arctan2(y, x)))


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, ab = poly[:-1], np.diff(poly, axis=0)
    t = np.clip(np.einsum("mkd,kd->mk", points[:, None] - a, ab) / (ab * ab).sum(axis=1), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=2).min(axis=1)


def nearest_lane(city_map: CityMap, p: np.ndarray, heading: np.ndarray) -> tuple[int, float]:
    """Row and distance of the lane nearest to p among those heading within 45° of `heading`."""
    best, best_d = -1, np.inf
    h = heading / np.linalg.norm(heading)
    for r in range(city_map.num_lanes):
        c = city_map.centerline(r)
        seg = np.diff(c, axis=0)
        a = c[:-1]
        t = np.clip(((p - a) * seg).sum(axis=1) / (seg * seg).sum(axis=1), 0, 1)
        d = np.linalg.norm(p - (a + t[:, None] * seg), axis=1)
        k = int(d.argmin())
        if d[k] < best_d and seg[k] @ h > np.cos(np.pi / 4) * np.linalg.norm(seg[k]):
            best, best_d = r, float(d[k])
    return best, best_d


def successor_chain(city_map: CityMap, row: int, depth: int = 6) -> set[int]:
    seen, frontier = {row}, [row]
    for _ in range(depth):
        frontier = [int(s) for r in frontier
                    for s in city_map.suc_rows[city_map.suc_offsets[r]:city_map.suc_offsets[r + 1]]]
        seen.update(frontier)
    return seen


def is_lane_change(city_map: CityMap, xy: np.ndarray) -> bool:
    """The lane-change rule (docs/labels.md#lane-change) on the step-19 and step-49 positions."""
    start, d0 = nearest_lane(city_map, xy[OBS_STEPS - 1], xy[OBS_STEPS - 1] - xy[OBS_STEPS - 2])
    end, d1 = nearest_lane(city_map, xy[-1], xy[-1] - xy[OBS_STEPS - 1])
    chain = successor_chain(city_map, start)
    neighbours = {int(n) for r in chain for n in (city_map.left[r], city_map.right[r]) if n >= 0}
    no_turn = city_map.turn[start] == 0 and city_map.turn[end] == 0
    return (end != start and end in neighbours and end not in chain and no_turn
            and d0 < LANE_WIDTH and d1 < LANE_WIDTH)


# ---- format ---------------------------------------------------------------------------------


def test_same_rng_state_gives_identical_scene(generator: TrafficGenerator) -> None:
    a = generator.scene(7, TOTAL_STEPS, np.random.default_rng(3))
    b = generator.scene(7, TOTAL_STEPS, np.random.default_rng(3))
    c = generator.scene(7, TOTAL_STEPS, np.random.default_rng(4))
    sa, sb = a.sequence, b.sequence
    assert (a.maneuver, a.agent_lane_ids, sa.track_ids) == (b.maneuver, b.agent_lane_ids,
                                                            sb.track_ids)
    for f in ("timestamps", "object_types", "row_track", "row_step", "xy"):
        assert np.array_equal(getattr(sa, f), getattr(sb, f)), f
    assert sa.track_ids != c.sequence.track_ids
    # a fresh generator on the same map produces the same bytes too
    d = TrafficGenerator(four_way_intersection(), PROFILES["dense"].traffic)
    assert np.array_equal(d.scene(7, TOTAL_STEPS, np.random.default_rng(3)).sequence.xy, sa.xy)


@pytest.mark.parametrize("num_steps", [TOTAL_STEPS, OBS_STEPS])
def test_tracks_types_and_ids(generator: TrafficGenerator, num_steps: int) -> None:
    rng = np.random.default_rng(21)
    prof = generator.profile
    for i in range(20):
        scene = generator.scene(i, num_steps, rng)
        seq = scene.sequence
        assert seq.seq_id == i and seq.city == City.PIT and isinstance(scene.maneuver, Maneuver)
        assert seq.num_steps == num_steps
        types = seq.object_types
        assert types.dtype == np.int8 and types[0] == ObjectType.AGENT
        assert (types == ObjectType.AGENT).sum() == 1 and (types == ObjectType.AV).sum() == 1
        assert prof.min_others <= (types == ObjectType.OTHERS).sum() <= prof.max_others
        assert seq.track_ids[int(np.flatnonzero(types == ObjectType.AV)[0])] == AV_TRACK_ID
        assert len(set(seq.track_ids)) == seq.num_tracks
        assert all(str(uuid.UUID(t)) == t for t in seq.track_ids)
        assert list(seq.track_ids[1:]) == sorted(seq.track_ids[1:])
        # rows sorted by (track, step), unique; AGENT and AV observed at every step
        key = seq.row_track.astype(np.int64) * 1000 + seq.row_step
        assert np.all(np.diff(key) > 0)
        assert seq.row_track.dtype == np.int32 and seq.row_step.dtype == np.int16
        _, valid = seq.dense()
        assert valid[0].all() and valid[types == ObjectType.AV].all()
        assert valid.any(axis=1).all() and np.isfinite(seq.xy).all()
        assert np.allclose(np.diff(seq.timestamps), 0.1, atol=1e-5)
        assert 3.15e8 <= seq.timestamps[0] <= 3.16e8


def test_epoch_and_timestamp_text_round_trip(generator: TrafficGenerator) -> None:
    seq = generator.scene(1, TOTAL_STEPS, np.random.default_rng(0), epoch=315_000_000.5).sequence
    assert seq.timestamps[0] == 315_000_000.5
    assert np.allclose(seq.timestamps, 315_000_000.5 + 0.1 * np.arange(TOTAL_STEPS), atol=1e-6)
    assert all(float(f"{t:.6f}") == t for t in seq.timestamps)


def test_test_split_scenes_still_record_the_maneuver(generator: TrafficGenerator) -> None:
    scene = generator.scene(5, OBS_STEPS, np.random.default_rng(1), maneuver=Maneuver.TURN_LEFT)
    assert scene.maneuver == Maneuver.TURN_LEFT and scene.sequence.num_steps == OBS_STEPS
    assert agent_track(scene).shape == (OBS_STEPS, 2)


def test_profiles() -> None:
    tiny, default, dense = (PROFILES[n].traffic for n in ("tiny", "default", "dense"))
    assert tiny.max_others < default.max_others < dense.max_others == 40
    assert dense.min_others == 5


# ---- kinematics -----------------------------------------------------------------------------


def test_agent_kinematics_without_measurement_noise(city_map: CityMap) -> None:
    gen = TrafficGenerator(city_map, replace(PROFILES["tiny"].traffic, position_noise=0.0))
    rng = np.random.default_rng(5)
    for i in range(120):
        xy = agent_track(gen.scene(i, TOTAL_STEPS, rng, maneuver=Maneuver(i % 6)))
        speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
        accel = np.linalg.norm(np.diff(xy, 2, axis=0), axis=1) / 0.01
        assert speed.max() <= 20.0 + 1e-3, i
        assert accel.max() <= 4.0 + 0.01, i  # 1e-4 m rounding of positions adds ≤ 0.004


def test_agent_kinematics_with_noise(forced: dict) -> None:
    for scenes in forced.values():
        for scene in scenes:
            xy = agent_track(scene)
            speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
            accel = np.linalg.norm(xy[10:] - 2 * xy[5:-5] + xy[:-10], axis=1) / 0.5 ** 2
            assert speed.max() <= 20.6 and accel.max() <= 4.3


def test_agent_follows_its_route_centerlines(city_map: CityMap, forced: dict) -> None:
    for maneuver, scenes in forced.items():
        for scene in scenes[:20]:
            xy = agent_track(scene)
            lines = [city_map.centerline(city_map.row_of[i]) for i in scene.agent_lane_ids]
            d = np.min([polyline_distance(xy, c) for c in lines], axis=0)
            if maneuver == Maneuver.LANE_CHANGE:
                assert d.max() <= LANE_WIDTH / 2 + 0.5 and d[-1] <= 1.0
            else:
                assert d.max() <= 1.0, maneuver


# ---- maneuvers ------------------------------------------------------------------------------


def test_turn_endpoints(forced: dict) -> None:
    left = [endpoint_angle_deg(agent_track(s)) for s in forced[Maneuver.TURN_LEFT]]
    right = [endpoint_angle_deg(agent_track(s)) for s in forced[Maneuver.TURN_RIGHT]]
    assert min(left) > 20.0 and max(right) < -20.0


def test_turns_use_connectors_of_their_direction_in_the_future(city_map: CityMap,
                                                                forced: dict) -> None:
    """The route holds a connector of the turn's direction, not yet turned into at step 19."""
    for maneuver, code in ((Maneuver.TURN_LEFT, TurnDirection.LEFT),
                           (Maneuver.TURN_RIGHT, TurnDirection.RIGHT)):
        for scene in forced[maneuver]:
            rows = [city_map.row_of[i] for i in scene.agent_lane_ids]
            turns = [int(city_map.turn[r]) for r in rows]
            assert code in turns and (3 - code) not in turns
            c = city_map.centerline(rows[turns.index(code)])
            xy = agent_track(scene)
            a, b = c[1] - c[0], xy[OBS_STEPS - 1] - xy[OBS_STEPS - 2]
            off = np.degrees(abs(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)))
            assert off <= 15.0, (maneuver, off)


def test_straight_maneuvers_stay_within_20_degrees(forced: dict) -> None:
    for maneuver in (*LONGITUDINAL, Maneuver.LANE_CHANGE):
        angles = [endpoint_angle_deg(agent_track(s)) for s in forced[maneuver]]
        assert max(abs(a) for a in angles) <= 20.0, maneuver


def test_longitudinal_classes_are_separated_by_endpoint_x(forced: dict) -> None:
    x = {m: np.array([to_scene_frame(agent_track(s))[-1, 0] for s in forced[m]])
         for m in LONGITUDINAL}
    assert x[Maneuver.DECELERATE].max() < x[Maneuver.MAINTAIN_SPEED].min()
    assert x[Maneuver.MAINTAIN_SPEED].max() < x[Maneuver.ACCELERATE].min()


def test_longitudinal_order_at_equal_starting_speed(generator: TrafficGenerator) -> None:
    """Among scenes with the same step-19 speed: accelerate > maintain > decelerate in endpoint x.

    The classes' step-19 speeds overlap pairwise (decelerate/maintain around 7-8 m/s,
    maintain/accelerate around 10 m/s), so each pair is compared within its common speed bin.
    """
    rng = np.random.default_rng(31)
    rows = []
    for m in LONGITUDINAL:
        for i in range(150):
            xy = agent_track(generator.scene(i, TOTAL_STEPS, rng, maneuver=m))
            v19 = np.linalg.norm(xy[OBS_STEPS - 1] - xy[OBS_STEPS - 2]) / 0.1
            rows.append((m, v19, to_scene_frame(xy)[-1, 0]))
    for slow, fast, lo, hi in ((Maneuver.DECELERATE, Maneuver.MAINTAIN_SPEED, 7.0, 8.0),
                               (Maneuver.MAINTAIN_SPEED, Maneuver.ACCELERATE, 9.6, 10.6)):
        xs = {m: [x for mm, v, x in rows if mm == m and lo <= v <= hi] for m in (slow, fast)}
        assert min(len(xs[slow]), len(xs[fast])) >= 5, (slow, fast, xs)
        assert np.mean(xs[fast]) > np.mean(xs[slow]) + 5.0


def test_lane_change_moves_one_lane_and_matches_the_spec_rule(city_map: CityMap,
                                                              forced: dict) -> None:
    for scene in forced[Maneuver.LANE_CHANGE]:
        xy = agent_track(scene)
        assert is_lane_change(city_map, xy)
        start, _ = nearest_lane(city_map, xy[OBS_STEPS - 1], xy[OBS_STEPS - 1] - xy[OBS_STEPS - 2])
        chain = successor_chain(city_map, start)
        lateral = min(polyline_distance(xy[-1:], city_map.centerline(r))[0] for r in chain)
        assert abs(lateral - LANE_WIDTH) <= 0.8
    for m in (*LONGITUDINAL, Maneuver.TURN_LEFT, Maneuver.TURN_RIGHT):
        assert not any(is_lane_change(city_map, agent_track(s)) for s in forced[m][:20]), m


def test_maneuver_frequencies_are_skewed_to_straight(city_map: CityMap) -> None:
    gen = TrafficGenerator(city_map, PROFILES["tiny"].traffic)
    rng = np.random.default_rng(41)
    counts = np.bincount([int(gen.scene(i, OBS_STEPS, rng).maneuver) for i in range(500)],
                         minlength=6) / 500
    expected = np.asarray(gen.profile.maneuver_weights)
    assert np.all(np.abs(counts - expected) <= 3.5 * np.sqrt(expected * (1 - expected) / 500))
    straight = counts[list(LONGITUDINAL)].sum()
    assert straight > 0.5 and counts[Maneuver.LANE_CHANGE] < counts[Maneuver.TURN_LEFT] + 0.05


def test_unavailable_maneuver_is_refused_and_never_drawn() -> None:
    gen = TrafficGenerator(straight_road(), TrafficProfile(min_others=5, max_others=6))
    assert Maneuver.TURN_LEFT not in gen.available and Maneuver.LANE_CHANGE in gen.available
    with pytest.raises(ValueError, match="TURN_LEFT"):
        gen.scene(0, TOTAL_STEPS, np.random.default_rng(0), maneuver=Maneuver.TURN_LEFT)
    rng = np.random.default_rng(1)
    drawn = {gen.scene(i, TOTAL_STEPS, rng).maneuver for i in range(40)}
    assert drawn <= set(gen.available) and Maneuver.LANE_CHANGE in drawn


# ---- scene sampling and OTHERS --------------------------------------------------------------


def test_agent_is_mostly_near_an_intersection(city_map: CityMap, random_scenes: list) -> None:
    inter = np.concatenate([city_map.centerline(r)
                            for r in np.flatnonzero(city_map.is_intersection)])
    near = [np.linalg.norm(inter - agent_track(s)[OBS_STEPS - 1], axis=1).min() <= 50.0
            for s in random_scenes]
    assert np.mean(near) >= 0.8


def test_others_are_near_fragmented_and_some_parked(random_scenes: list) -> None:
    late = early = gaps = parked = 0
    for scene in random_scenes:
        seq = scene.sequence
        pos, valid = seq.dense()
        at19 = valid[:, OBS_STEPS - 1]
        assert np.all(np.abs(pos[at19, OBS_STEPS - 1] - pos[0, OBS_STEPS - 1]) <= 100.0)
        for k in np.flatnonzero(seq.object_types == ObjectType.OTHERS):
            steps = np.flatnonzero(valid[k])
            late += steps[0] > 0
            early += steps[-1] < seq.num_steps - 1
            gaps += len(steps) < steps[-1] - steps[0] + 1
            if len(steps) == seq.num_steps:  # parked: still for the whole sequence
                parked += np.abs(pos[k] - pos[k].mean(axis=0)).max() < 0.1
    assert min(late, early, gaps, parked) >= 5, (late, early, gaps, parked)


def test_density_grows_with_profile(city_map: CityMap) -> None:
    means = []
    for name in ("tiny", "default", "dense"):
        gen = TrafficGenerator(city_map, PROFILES[name].traffic)
        rng = np.random.default_rng(51)
        counts = []
        for i in range(40):
            pos, valid = gen.scene(i, TOTAL_STEPS, rng).sequence.dense()
            p = pos[:, OBS_STEPS - 1]
            counts.append((valid[:, OBS_STEPS - 1]
                           & np.all(np.abs(p - p[0]) <= 100.0, axis=1)).sum())
        means.append(np.mean(counts))
    assert means[0] < means[1] < means[2] and 12.0 <= means[2] <= 20.0, means


def test_runs_on_generated_city() -> None:
    segments = generate_city(City.MIA, PROFILES["tiny"].roads, np.random.default_rng(0))
    gen = TrafficGenerator(CityMap.from_segments(City.MIA, segments), PROFILES["tiny"].traffic)
    rng = np.random.default_rng(1)
    for i in range(30):
        m = gen.available[i % len(gen.available)]
        scene = gen.scene(i, TOTAL_STEPS, rng, maneuver=m)
        angle = endpoint_angle_deg(agent_track(scene))
        if m == Maneuver.TURN_LEFT:
            assert angle > 20.0
        elif m == Maneuver.TURN_RIGHT:
            assert angle < -20.0
        else:
            assert abs(angle) <= 20.0


def test_equal_size_clustering_recovers_the_true_maneuvers(city_map: CityMap) -> None:
    """Maneuver labels (docs/labels.md#maneuvers) agree with the generator's ground truth."""
    kmc = pytest.importorskip("k_means_constrained")
    gen = TrafficGenerator(city_map, PROFILES["tiny"].traffic)
    rng = np.random.default_rng(61)
    scenes = [gen.scene(i, TOTAL_STEPS, rng) for i in range(600)]
    ends = np.array([to_scene_frame(agent_track(s))[-1] for s in scenes])
    truth = np.array([int(s.maneuver) for s in scenes])
    lon = np.abs(np.degrees(np.arctan2(ends[:, 1], ends[:, 0]))) <= 20.0
    assert set(truth[lon]) <= {0, 1, 2, 5} and set(truth[~lon]) <= {3, 4}
    for group, k in ((lon, 3), (~lon, 2)):
        x = ends[group]
        n = len(x)
        fit = kmc.KMeansConstrained(n_clusters=k, size_min=n // k - 1, size_max=n // k + 1,
                                    random_state=0).fit(x)
        centres = fit.cluster_centers_
        if k == 3:  # decelerate < maintain < accelerate by centre x
            rank = np.argsort(np.argsort(centres[:, 0]))
            names = np.array([Maneuver.DECELERATE, Maneuver.MAINTAIN_SPEED,
                              Maneuver.ACCELERATE])[rank]
        else:
            names = np.where(centres[:, 1] > 0, Maneuver.TURN_LEFT, Maneuver.TURN_RIGHT)
        labels, t = names[fit.labels_], truth[group]
        keep = t != Maneuver.LANE_CHANGE
        assert np.mean(labels[keep] == t[keep]) >= 0.9, k


def test_csv_round_trip(generator: TrafficGenerator) -> None:
    forecasting = pytest.importorskip("ssl_lanes.pipeline.argoverse.forecasting")
    rng = np.random.default_rng(71)
    for num_steps in (TOTAL_STEPS, OBS_STEPS):
        seq = generator.scene(3, num_steps, rng).sequence
        back = forecasting.parse_forecasting_csv(forecasting.forecasting_csv_bytes(seq), "3.csv",
                                                 expected_steps=num_steps)
        assert back.track_ids == seq.track_ids
        for f in ("timestamps", "object_types", "row_track", "row_step", "xy"):
            assert np.array_equal(getattr(back, f), getattr(seq, f)), f
