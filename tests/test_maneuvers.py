"""Maneuver labels (docs/labels.md#maneuvers): k-means, group rule, lane change, the stage."""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.params import ManeuverLabelsParams
from ssl_lanes.pipeline.maneuvers.fit import (
    ManeuverModel,
    endpoint_groups,
    fit_endpoints,
    load_model,
    size_limits,
)
from ssl_lanes.pipeline.maneuvers.labels import CLASS_NAMES, LATERAL, LONGITUDINAL, read_labels
from ssl_lanes.pipeline.maneuvers.lane_change import (
    lane_change_rule,
    lane_distances,
    successor_reach,
)
from ssl_lanes.pipeline.maneuvers.stage import (
    COLUMNS,
    agent_futures,
    agreement,
    fit_maneuvers,
    read_ground_truth,
    run_maneuvers,
)
from ssl_lanes.pipeline.shards import ShardRows, iter_scenes
from ssl_lanes.pipeline.types import Maneuver
from ssl_lanes.testing import synthetic_shards

M = Maneuver
OUTS = ("centres.json", "fit_report.json", "train.parquet", "val.parquet", "test.parquet")


# ---------------------------------------------------------------------------------------------
# fitting


@pytest.mark.parametrize("n", [3, 4, 5, 10, 31, 100, 997, 20000])
@pytest.mark.parametrize("k", [2, 3])
@pytest.mark.parametrize("tol", [0.0, 0.01, 0.1])
def test_size_limits_are_feasible_and_tight(n: int, k: int, tol: float) -> None:
    lo, hi = size_limits(n, k, tol)
    assert k * lo <= n <= k * hi
    assert lo <= n / k <= hi
    assert lo >= math.floor(n / k * (1 - tol)) - 1 and hi <= math.ceil(n / k * (1 + tol)) + 1
    if tol == 0.0:
        assert (lo, hi) == (n // k, -(-n // k))


def _blobs(rng: np.random.Generator, centres: list[tuple[float, float]], n: list[int],
           scale: float = 0.5) -> np.ndarray:
    return np.concatenate([rng.normal(c, scale, size=(m, 2)) for c, m in zip(centres, n,
                                                                               strict=True)])


def test_fit_names_clusters_by_x_and_by_sign_of_y() -> None:
    rng = np.random.default_rng(1)
    # longitudinal blobs listed out of order; lateral: left (+y) and right (-y)
    lon = _blobs(rng, [(40.0, 0.0), (5.0, 0.0), (20.0, 0.0)], [50, 50, 50])
    lat = _blobs(rng, [(8.0, -9.0), (8.0, 9.0)], [40, 40])
    e = rng.permutation(np.concatenate([lon, lat]))
    model = fit_endpoints(e, ManeuverLabelsParams(n_init=3))
    np.testing.assert_allclose(model.longitudinal, [[5, 0], [20, 0], [40, 0]], atol=0.3)
    np.testing.assert_allclose(model.lateral, [[8, 9], [8, -9]], atol=0.3)
    rep = model.report["groups"]
    assert rep["longitudinal"]["cluster_sizes"] == {"decelerate": 50, "maintain_speed": 50,
                                                    "accelerate": 50}
    assert rep["lateral"]["cluster_sizes"] == {"turn_left": 40, "turn_right": 40}
    assert rep["lateral"]["opposite_y_signs"] is True
    # the centres are the means of their (constrained) clusters: recompute from the blobs
    np.testing.assert_allclose(model.longitudinal[0], lon[50:100].mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(model.lateral[0], lat[40:].mean(axis=0), atol=1e-9)
    labels, groups = model.assign(e)
    assert (groups >= 0).all()
    assert np.bincount(labels, minlength=6).tolist() == [50, 50, 50, 40, 40, 0]


def test_fit_clusters_have_equal_sizes_on_a_continuous_distribution() -> None:
    """Skewed endpoint x: unconstrained k-means gives unequal clusters, the constraint does not."""
    rng = np.random.default_rng(2)
    n_lon = 1201
    x = rng.exponential(8.0, n_lon)
    lon = np.stack([x + 3.0, rng.normal(0, 0.3, n_lon)], axis=1)
    lat = np.stack([rng.uniform(2, 15, 300), rng.choice([-1, 1], 300) * rng.uniform(5, 15, 300)],
                   axis=1)
    p = ManeuverLabelsParams(n_init=2, size_tolerance=0.01, lateral_equal_size=False)
    model = fit_endpoints(np.concatenate([lon, lat]), p)
    g = model.report["groups"]["longitudinal"]
    assert g["endpoints"] == g["sample_size"] == n_lon
    lo, hi = math.floor(n_lon / 3 * 0.99), math.ceil(n_lon / 3 * 1.01)
    assert (g["size_min"], g["size_max"]) == (lo, hi)
    sizes = list(g["cluster_sizes"].values())
    assert sum(sizes) == n_lon and all(lo <= s <= hi for s in sizes)
    # ordered by x
    assert np.all(np.diff(model.longitudinal[:, 0]) > 0)
    # unconstrained lateral: no size limits recorded
    assert model.report["groups"]["lateral"]["size_min"] is None
    assert model.lateral[0, 1] > 0 > model.lateral[1, 1]


def test_fit_samples_large_groups_deterministically() -> None:
    rng = np.random.default_rng(3)
    e = np.concatenate([np.stack([rng.uniform(5, 60, 900), rng.normal(0, 0.5, 900)], axis=1),
                        _blobs(rng, [(5.0, 8.0), (5.0, -8.0)], [30, 30])])
    p = ManeuverLabelsParams(sample_size=300, n_init=2, seed=7)
    a, b = fit_endpoints(e, p), fit_endpoints(e, p)
    rep = a.report["groups"]["longitudinal"]
    assert rep["endpoints"] == 900 and rep["sample_size"] == 300
    assert sum(rep["cluster_sizes"].values()) == 300
    assert all(99 <= s <= 101 for s in rep["cluster_sizes"].values())
    assert a.report["groups"]["lateral"]["sample_size"] == 60
    assert a.report == b.report
    np.testing.assert_array_equal(a.longitudinal, b.longitudinal)
    c = fit_endpoints(e, ManeuverLabelsParams(sample_size=300, n_init=2, seed=8))
    assert not np.array_equal(a.longitudinal, c.longitudinal)  # the seed matters


def test_fit_needs_enough_endpoints_per_group() -> None:
    e = np.array([[10.0, 0.0], [20.0, 0.0], [30.0, 0.0], [5.0, 5.0]])  # one lateral endpoint
    with pytest.raises(DataError, match="lateral"):
        fit_endpoints(e, ManeuverLabelsParams())


def test_params_are_validated() -> None:
    with pytest.raises(ConfigError):
        ManeuverLabelsParams(lateral_angle_deg=0.0)
    with pytest.raises(ConfigError):
        ManeuverLabelsParams(size_tolerance=1.0)
    with pytest.raises(ConfigError):
        ManeuverLabelsParams(lane_width=-1.0)


# ---------------------------------------------------------------------------------------------
# group rule and assignment

MODEL = ManeuverModel(longitudinal=np.array([[5.0, 0.0], [20.0, 0.5], [40.0, -0.5]]),
                      lateral=np.array([[10.0, 12.0], [9.0, -11.0]]))


@pytest.mark.parametrize(("deg", "group"), [(0.0, 0), (19.9, 0), (-19.9, 0), (20.1, 1),
                                            (-20.1, 1), (90.0, 1), (179.0, 1), (-179.0, 1)])
@pytest.mark.parametrize("r", [0.5, 30.0])
def test_twenty_degree_boundary(deg: float, group: int, r: float) -> None:
    e = np.array([[r * math.cos(math.radians(deg)), r * math.sin(math.radians(deg))]])
    assert endpoint_groups(e, 20.0).tolist() == [group]
    labels, groups = MODEL.assign(e)
    assert groups.tolist() == [group]
    assert (labels[0] in [int(m) for m in (LONGITUDINAL if group == 0 else LATERAL)])


def test_stationary_radius_keeps_tiny_endpoints_longitudinal() -> None:
    e = np.array([[-0.01, 0.005], [-3.0, 1.0]])
    assert endpoint_groups(e, 20.0).tolist() == [1, 1]  # the plain angle rule
    assert endpoint_groups(e, 20.0, stationary_radius=0.5).tolist() == [0, 1]


def _brute_force(e: np.ndarray, lc: np.ndarray, model: ManeuverModel) -> list[int]:
    out = []
    for (x, y), change in zip(e.tolist(), lc.tolist(), strict=True):
        if not (math.isfinite(x) and math.isfinite(y)):
            out.append(-1)
            continue
        lateral = abs(math.degrees(math.atan2(y, x))) > model.lateral_angle_deg
        centres, names = (model.lateral, LATERAL) if lateral else (model.longitudinal,
                                                                  LONGITUDINAL)
        d = [math.hypot(x - cx, y - cy) for cx, cy in centres.tolist()]
        label = int(names[d.index(min(d))])
        out.append(int(M.LANE_CHANGE) if change and not lateral else label)
    return out


def test_assignment_is_the_nearest_centre_within_the_group() -> None:
    rng = np.random.default_rng(4)
    e = np.stack([rng.uniform(-10, 60, 3000), rng.uniform(-30, 30, 3000)], axis=1)
    e[rng.random(3000) < 0.05] = np.nan
    lc = rng.random(3000) < 0.2
    labels, groups = MODEL.assign(e, lc)
    assert labels.dtype == np.int8 and groups.dtype == np.int8
    assert labels.tolist() == _brute_force(e, lc, MODEL)
    assert ((groups == -1) == np.isnan(e[:, 0])).all()
    # a lateral endpoint near a longitudinal centre still gets a lateral label
    labels, groups = MODEL.assign(np.array([[20.0, 8.0]]))
    assert groups.tolist() == [1] and labels.tolist() == [int(M.TURN_LEFT)]


def test_model_round_trips_through_json() -> None:
    back = ManeuverModel.from_centres_json(MODEL.centres_json())
    np.testing.assert_array_equal(back.longitudinal, MODEL.longitudinal)
    np.testing.assert_array_equal(back.lateral, MODEL.lateral)
    assert MODEL.centres_json()["longitudinal"]["names"] == ["decelerate", "maintain_speed",
                                                             "accelerate"]


def test_agreement_confusion_oracle() -> None:
    true = np.array([0, 0, 1, 2, 5, 5, 3, -1])
    pred = np.array([0, 1, 1, 2, 5, 0, 3, 4])
    a = agreement(true, pred)
    assert a["scenes"] == 7 and a["accuracy"] == round(5 / 7, 4)
    cm = np.zeros((6, 6), dtype=int)
    for t, p in zip(true, pred, strict=True):
        if t >= 0:
            cm[t, p] += 1
    assert a["confusion"] == cm.tolist()
    assert a["recall"]["maintain_speed"] == 0.5 and a["recall"]["turn_right"] is None
    assert a["majority_baseline"] == round(2 / 7, 4)
    assert a["classes"] == list(CLASS_NAMES)


# ---------------------------------------------------------------------------------------------
# lane change on hand-built lane graphs


def _lane(points: list[tuple[float, float]], n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Node centres and segment vectors of a polyline resampled to n segments."""
    p = np.asarray(points, dtype=np.float64)
    t = np.linspace(0, 1, n + 1)
    seg = np.linspace(0, 1, len(p))
    pts = np.stack([np.interp(t, seg, p[:, 0]), np.interp(t, seg, p[:, 1])], axis=1)
    return (pts[1:] + pts[:-1]) / 2, pts[1:] - pts[:-1]


def _scene(lanes: list[list[tuple[float, float]]], suc=(), left=(), right=(),
           turn_lanes=()) -> dict[str, np.ndarray]:
    ctrs, feats, idcs = [], [], []
    for i, pts in enumerate(lanes):
        c, f = _lane(pts)
        ctrs.append(c)
        feats.append(f)
        idcs.append(np.full(len(c), i))
    idcs_ = np.concatenate(idcs).astype(np.int32)
    turn = np.zeros((len(idcs_), 2), dtype=bool)
    turn[np.isin(idcs_, turn_lanes), 0] = True

    def pairs(x: tuple) -> np.ndarray:
        return np.array(x, dtype=np.int32).reshape(-1, 2)

    return {"node_ctrs": np.concatenate(ctrs).astype(np.float32),
            "node_feats": np.concatenate(feats).astype(np.float32), "lane_idcs": idcs_,
            "turn": turn, "lane_ids": np.arange(len(lanes), dtype=np.int64) + 100,
            "suc_pairs": pairs(suc), "left_pairs": pairs(left), "right_pairs": pairs(right)}


P = ManeuverLabelsParams()
EAST = np.array([1.0, 0.0])
# lane 0 along y = 0, lane 1 its left neighbour along y = 3.7, both x ∈ [-20, 60]
TWO = _scene([[(-20, 0), (60, 0)], [(-20, 3.7), (60, 3.7)]], left=[(0, 1)], right=[(1, 0)])


def test_lane_change_onto_the_neighbour() -> None:
    assert lane_change_rule(TWO, np.array([40.0, 3.6]), EAST, P)
    # the relation recorded on one side only is enough
    one_side = dict(TWO, right_pairs=np.zeros((0, 2), dtype=np.int32))
    assert lane_change_rule(one_side, np.array([40.0, 3.6]), EAST, P)
    only_right = dict(TWO, left_pairs=np.zeros((0, 2), dtype=np.int32))
    assert lane_change_rule(only_right, np.array([40.0, 3.6]), EAST, P)


def test_no_lane_change_on_the_same_lane() -> None:
    assert not lane_change_rule(TWO, np.array([40.0, 0.2]), EAST, P)
    assert not lane_change_rule(TWO, np.array([40.0, 1.7]), EAST, P)  # still nearer lane 0


def test_no_lane_change_with_a_turn_lane() -> None:
    for t in (0, 1):
        s = _scene([[(-20, 0), (60, 0)], [(-20, 3.7), (60, 3.7)]], left=[(0, 1)], turn_lanes=[t])
        assert not lane_change_rule(s, np.array([40.0, 3.6]), EAST, P)


def test_no_lane_change_far_from_every_centerline() -> None:
    assert not lane_change_rule(TWO, np.array([40.0, 3.7 + 3.9]), EAST, P)  # 3.9 m > 3.8 m
    assert lane_change_rule(TWO, np.array([40.0, 3.7 + 3.7]), EAST, P)
    assert not lane_change_rule(TWO, np.array([80.0, 3.7]), EAST, P)  # past the lanes' ends
    # the start is far from both lanes
    far = _scene([[(-20, 5), (60, 5)], [(-20, 8.7), (60, 8.7)]], left=[(0, 1)])
    assert not lane_change_rule(far, np.array([40.0, 8.7]), EAST, P)


def test_no_lane_change_without_neighbour_relation_or_against_the_heading() -> None:
    unrelated = dict(TWO, left_pairs=np.zeros((0, 2), dtype=np.int32),
                     right_pairs=np.zeros((0, 2), dtype=np.int32))
    assert not lane_change_rule(unrelated, np.array([40.0, 3.6]), EAST, P)
    # neighbour lane drawn in the opposite direction: not heading-aligned at the end
    opposite = _scene([[(-20, 0), (60, 0)], [(60, 3.7), (-20, 3.7)]], left=[(0, 1)])
    assert not lane_change_rule(opposite, np.array([40.0, 3.6]), EAST, P)
    assert not lane_change_rule(TWO, np.array([40.0, 3.6]), np.array([0.0, 1.0]), P)  # 90° off


def test_lane_change_through_the_successor_chain() -> None:
    # 0: x ∈ [-20, 20] → successor 2: x ∈ [20, 60]; 1 (y = 3.7, x ∈ [20, 60]) is 2's left only
    lanes = [[(-20, 0), (20, 0)], [(20, 3.7), (60, 3.7)], [(20, 0), (60, 0)]]
    chain = _scene(lanes, suc=[(0, 2)], left=[(2, 1)])
    assert lane_change_rule(chain, np.array([40.0, 3.6]), EAST, P)
    assert not lane_change_rule(chain, np.array([40.0, 0.1]), EAST, P)  # followed 0 → 2
    no_suc = _scene(lanes, left=[(2, 1)])
    assert not lane_change_rule(no_suc, np.array([40.0, 3.6]), EAST, P)
    assert not lane_change_rule(chain, np.array([40.0, 3.6]), EAST,
                                ManeuverLabelsParams(successor_hops=0))


def test_a_fork_is_not_a_lane_change() -> None:
    """Lane 2 forks off lane 0 at x = −2 (0.33 m from the origin, within the tie margin) and
    continues as lane 1, lane 0's left neighbour: an AGENT that followed it changed no lane."""
    lanes = [[(-20, 0), (60, 0)], [(20, 3.7), (60, 3.7)], [(-2, 0), (20, 3.7)]]
    fork = _scene(lanes, suc=[(2, 1)], left=[(0, 1)])
    end = np.array([40.0, 3.6])
    assert not lane_change_rule(fork, end, EAST, P)
    assert lane_change_rule(fork, end, EAST, ManeuverLabelsParams(tie_margin=0.0))
    assert lane_change_rule(fork, end, EAST, ManeuverLabelsParams(tie_margin=0.3))


def _point_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab, ap = b - a, p - a
    t = 0.0 if ab @ ab == 0 else min(1.0, max(0.0, float(ap @ ab / (ab @ ab))))
    return float(np.linalg.norm(ap - t * ab))


def test_lane_distances_match_a_loop() -> None:
    rng = np.random.default_rng(5)
    c = rng.uniform(-30, 30, (40, 2))
    f = rng.normal(0, 4, (40, 2))
    idcs = rng.integers(0, 7, 40)
    pts = rng.uniform(-30, 30, (5, 2))
    hd = rng.normal(0, 1, (5, 2))
    got = lane_distances(pts, hd, c, f, idcs, 8, 45.0)
    want = np.full((5, 8), np.inf)
    for i in range(5):
        for k in range(40):
            cos = hd[i] @ f[k] / (np.linalg.norm(hd[i]) * np.linalg.norm(f[k]))
            if cos >= math.cos(math.radians(45)):
                d = _point_segment(pts[i], c[k] - f[k] / 2, c[k] + f[k] / 2)
                want[i, idcs[k]] = min(want[i, idcs[k]], d)
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_successor_reach_counts_hops() -> None:
    suc = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5]])
    assert np.flatnonzero(successor_reach([0], suc, 0, 6)).tolist() == [0]
    assert np.flatnonzero(successor_reach([0], suc, 2, 6)).tolist() == [0, 1, 2]
    assert np.flatnonzero(successor_reach([0, 4], suc, 9, 6)).tolist() == [0, 1, 2, 3, 4, 5]


def test_agent_futures_pick_the_agent_and_a_robust_end_heading() -> None:
    slow = np.stack([0.05 * np.arange(1, 31), np.zeros(30)], axis=1)
    slow[29] = slow[28] + (0.0, 0.05)  # last step sideways: noise at walking speed
    other = np.full((30, 2), 99.0)
    gap = slow.copy()
    still = np.zeros((30, 2))
    futures = [slow, other, gap, still, other]  # scenes: [slow, other], [gap], [still, other]
    valid = np.ones((5, 30), dtype=bool)
    valid[2, 4] = False
    rows = ShardRows(seq_id=np.array([1, 2, 3]), city=["PIT"] * 3, orig=np.zeros((3, 2)),
                     theta=np.zeros(3),
                     values={"future": np.array(futures, np.float32), "future_valid": valid},
                     offsets={"future": np.array([0, 2, 3, 5]),
                              "future_valid": np.array([0, 2, 3, 5])})
    end, heading, full = agent_futures(rows, 0.0)
    assert full.tolist() == [True, False, True]
    np.testing.assert_allclose(end[0], slow[29], atol=1e-6)
    assert np.isnan(end[1]).all() and np.isnan(heading[1]).all()
    np.testing.assert_allclose(heading[0], (0.0, 0.05), atol=1e-6)
    np.testing.assert_array_equal(heading[2], (1.0, 0.0))  # did not move: the start heading
    _, heading, _ = agent_futures(rows, 1.0)
    # latest point ≥ 1 m from future[29] = (1.45, 0.05) is future[8] = (0.45, 0): nearly +x
    np.testing.assert_allclose(heading[0], slow[29] - slow[8], atol=1e-6)
    assert abs(math.degrees(math.atan2(heading[0, 1], heading[0, 0]))) < 5


# ---------------------------------------------------------------------------------------------
# the stage on a tiny synthetic dataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("maneuvers")
    root, shards = base / "root", base / "shards"
    synthetic_shards(root, shards, seed=3, counts={"train": 60, "val": 30, "test": 10},
                     splits=("train", "val", "test"))
    return root, shards


@pytest.fixture(scope="module")
def run(tiny: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root, shards = tiny
    out = tmp_path_factory.mktemp("mnv_out")
    metrics = run_maneuvers(shards, out, root, ManeuverLabelsParams(n_init=4), progress=False)
    return out, metrics


def test_stage_writes_sorted_labels_for_every_scene(tiny: tuple[Path, Path],
                                                    run: tuple[Path, dict]) -> None:
    _, shards = tiny
    out, metrics = run
    model = load_model(out)
    for split in ("train", "val", "test"):
        t = read_labels(out, split).to_pydict()
        scenes = {int(s["seq_id"]): s for s in iter_scenes(shards / split, COLUMNS)}
        assert sorted(scenes) == t["seq_id"]
        assert metrics["splits"][split]["scenes"] == len(scenes)
        if split == "test":
            assert set(t["maneuver"]) == {-1} and set(t["group"]) == {-1}
            assert not any(t["lane_change"]) and all(math.isnan(x) for x in t["endpoint_x"])
            continue
        # endpoints are the AGENT's future[29]; labels are the model's nearest centre in group
        end = np.array([scenes[s]["future"][0, 29] for s in t["seq_id"]], dtype=np.float32)
        np.testing.assert_array_equal(np.stack([t["endpoint_x"], t["endpoint_y"]], 1), end)
        lc = np.array(t["lane_change"])
        assert t["maneuver"] == _brute_force(end.astype(np.float64), lc, model)
        assert min(t["maneuver"]) >= 0
    assert metrics["splits"]["test"]["counts"]["none"] == metrics["splits"]["test"]["scenes"]


def test_truth_column_is_the_generators_ground_truth(tiny: tuple[Path, Path],
                                                    run: tuple[Path, dict]) -> None:
    root, _ = tiny
    out, _ = run
    with (root / "ground_truth.csv").open() as f:
        rows = list(csv.DictReader(f))
    for split in ("train", "val", "test"):
        t = read_labels(out, split).to_pydict()
        want = {int(r["seq_id"]): CLASS_NAMES.index(r["maneuver"]) for r in rows
                if r["split"] == split}
        assert t["truth"] == [want.get(s, -1) for s in t["seq_id"]]
        assert split == "test" or min(t["truth"]) >= 0
    bare = run_maneuvers(tiny[1], out.parent / "no_truth", None, ManeuverLabelsParams(n_init=4),
                         progress=False)
    assert "agreement" not in bare["splits"]["val"]
    assert set(read_labels(out.parent / "no_truth", "val").column("truth").to_pylist()) == {-1}


def test_stage_fit_matches_fit_maneuvers(tiny: tuple[Path, Path], run: tuple[Path, dict]) -> None:
    _, shards = tiny
    out, _ = run
    model = fit_maneuvers(shards / "train", ManeuverLabelsParams(n_init=4))
    saved = load_model(out)
    np.testing.assert_array_equal(model.longitudinal, saved.longitudinal)
    np.testing.assert_array_equal(model.lateral, saved.lateral)


def test_stage_agrees_with_the_synthetic_ground_truth(tiny: tuple[Path, Path],
                                                      run: tuple[Path, dict]) -> None:
    root, _ = tiny
    out, metrics = run
    truth = read_ground_truth(root / "ground_truth.csv")
    for split in ("train", "val"):
        a = metrics["splits"][split]["agreement"]
        t = read_labels(out, split).to_pydict()
        true = [truth[split][s] for s in t["seq_id"]]
        assert a["confusion"] == agreement(np.array(true), np.array(t["maneuver"]))["confusion"]
        assert sum(map(sum, a["confusion"])) == len(true)
        print(f"{split}: accuracy {a['accuracy']} (majority {a['majority_baseline']})")
        assert a["accuracy"] > 0.4
        assert a["accuracy"] > a["majority_baseline"]
    assert "agreement" not in metrics["splits"]["test"]


def test_stage_reports(run: tuple[Path, dict]) -> None:
    out, metrics = run
    rep = __import__("json").loads((out / "fit_report.json").read_text())
    lon = rep["groups"]["longitudinal"]
    n = lon["sample_size"]
    assert all(math.floor(n / 3 * 0.99) <= s <= math.ceil(n / 3 * 1.01)
               for s in lon["cluster_sizes"].values())
    assert rep["seed"] == 0 and rep["train_scenes"] == 60
    assert "seconds" not in (out / "fit_report.json").read_text()
    assert metrics["fit_seconds"] >= 0 and metrics["splits"]["train"]["labelled"] == 60
    png = (out / "endpoints.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and b"Software" not in png


def test_stage_outputs_are_byte_identical(tiny: tuple[Path, Path], run: tuple[Path, dict],
                                          tmp_path: Path) -> None:
    root, shards = tiny
    out, _ = run
    run_maneuvers(shards, tmp_path, root, ManeuverLabelsParams(n_init=4), progress=False)
    for name in OUTS:
        assert (out / name).read_bytes() == (tmp_path / name).read_bytes(), name
    assert not list(tmp_path.glob(".*tmp*"))
    assert pq.ParquetFile(tmp_path / "train.parquet").schema_arrow.field("maneuver").type == "int8"


def test_stage_errors(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    root, shards = tiny
    with pytest.raises(DataError, match="no train shards"):
        run_maneuvers(tmp_path / "nothing", tmp_path / "out", root, progress=False)
    # a train split whose AGENTs have no future (the test shards) has no usable scene
    fake = tmp_path / "shards"
    shutil.copytree(shards / "test", fake / "train")
    shutil.copytree(shards / "test", fake / "test")
    with pytest.raises(DataError, match="no usable train scene"):
        run_maneuvers(fake, tmp_path / "out", root, splits=("train", "test"), progress=False)
    with pytest.raises(DataError, match="no val shards"):
        run_maneuvers(fake, tmp_path / "out", root, progress=False)


def test_training_side_loads_only_the_label_module() -> None:
    """train/ reads label files through `maneuvers.labels` alone: no k-means, rule or stage code."""
    import subprocess
    import sys

    code = ("import sys, ssl_lanes.train.trainer, ssl_lanes.train.evaluate, "
            "ssl_lanes.train.pretrain; "
            "print(sorted(m for m in sys.modules if m.startswith('ssl_lanes.pipeline.maneuvers')"
            " or m.startswith('k_means_constrained')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["['ssl_lanes.pipeline.maneuvers',",
                                  "'ssl_lanes.pipeline.maneuvers.labels']"]
