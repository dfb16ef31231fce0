"""`ssl-lanes synth --format argoverse2`: the synthetic cities as Argoverse 2 files, checked
against the official av2 package (its scenario and map readers), the real released files of
tests/data/av2/ (schema, JSON keys), the city maps the generator draws, and the project's own
validate / preprocess; traffic at the 110-step horizon."""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ssl_lanes.cli import main
from ssl_lanes.params import PreprocessParams
from ssl_lanes.pipeline.argoverse2 import scenario as av2_scenario
from ssl_lanes.pipeline.argoverse2.scenario import scenario_seq_id
from ssl_lanes.pipeline.preprocess.stage import preprocess_split
from ssl_lanes.pipeline.shards import iter_scenes, shard_layout, shard_paths
from ssl_lanes.pipeline.synth.dataset import generate_dataset
from ssl_lanes.pipeline.synth.profiles import PROFILES
from ssl_lanes.pipeline.synth.roads import generate_city
from ssl_lanes.pipeline.synth.traffic import (
    AV2_HORIZON,
    LONGITUDINAL_X_6S,
    TrafficGenerator,
    scene_endpoint,
)
from ssl_lanes.pipeline.types import City, CityMap, Maneuver
from ssl_lanes.testing import four_way_intersection

av2_mf = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
from av2.datasets.motion_forecasting.data_schema import TrackCategory  # noqa: E402
from av2.map.map_api import ArgoverseStaticMap  # noqa: E402

REAL = Path(__file__).parent / "data" / "av2" / "forecasting"
REAL_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
COUNTS = {"train": 12, "val": 6, "test": 4}
SEED = 3


def tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def scenario_dirs(root: Path, split: str) -> list[Path]:
    return sorted(p for p in (root / split).iterdir() if p.is_dir())


def city_maps(seed: int, profile: str = "tiny") -> dict[str, CityMap]:
    """The two cities `generate_dataset` draws for `seed` (by AV2 city name)."""
    out = {}
    for i, (city, name) in enumerate(((City.MIA, "miami"), (City.PIT, "pittsburgh"))):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(100 + i,)))
        out[name] = CityMap.from_segments(city, generate_city(city, PROFILES[profile].roads, rng))
    return out


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, ab = poly[:-1], np.diff(poly, axis=0)
    t = np.clip(np.einsum("mkd,kd->mk", points[:, None] - a, ab) / (ab * ab).sum(axis=1), 0, 1)
    return np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=2).min(axis=1)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("av2") / "root"
    generate_dataset(out, "tiny", SEED, COUNTS, workers=1, data_format="argoverse2")
    return out


def test_layout_and_same_seed_same_bytes(root: Path, tmp_path: Path) -> None:
    assert sorted(p.name for p in root.iterdir()) == [
        "SYNTHETIC.json", "ground_truth.csv", "test", "train", "val"]
    for split, n in COUNTS.items():
        dirs = scenario_dirs(root, split)
        assert len(dirs) == n
        for d in dirs:
            assert sorted(p.name for p in d.iterdir()) == [
                f"log_map_archive_{d.name}.json", f"scenario_{d.name}.parquet"]
    again = tmp_path / "again"  # two worker processes: same bytes
    generate_dataset(again, "tiny", SEED, COUNTS, workers=2, data_format="argoverse2")
    assert tree_hash(again) == tree_hash(root)
    other = tmp_path / "other"
    generate_dataset(other, "tiny", SEED + 1, COUNTS, workers=1, data_format="argoverse2")
    assert tree_hash(other) != tree_hash(root)
    meta = json.loads((root / "SYNTHETIC.json").read_text())
    assert meta["format"] == "argoverse2" and meta["steps"] == {"observed": 50, "future": 60}


def test_schema_and_json_keys_are_the_released_ones(root: Path) -> None:
    real = REAL / REAL_ID
    real_schema = pq.read_schema(real / f"scenario_{REAL_ID}.parquet").remove_metadata()
    real_map = json.loads((real / f"log_map_archive_{REAL_ID}.json").read_text())
    real_lane_keys = set(next(iter(real_map["lane_segments"].values())))
    for d in scenario_dirs(root, "train")[:3] + scenario_dirs(root, "test")[:1]:
        schema = pq.read_schema(d / f"scenario_{d.name}.parquet")
        assert schema.equals(real_schema), (schema, real_schema)
        text = (d / f"log_map_archive_{d.name}.json").read_text()
        doc = json.loads(text)
        assert text == json.dumps(doc, sort_keys=True)  # the released files' serialisation
        assert set(doc) == set(real_map)
        assert doc["drivable_areas"] == {} and doc["pedestrian_crossings"] == {}
        assert doc["lane_segments"]
        for key, lane in doc["lane_segments"].items():
            assert set(lane) == real_lane_keys and key == str(lane["id"])


def test_av2_reads_every_scenario_and_map(root: Path) -> None:
    maps = city_maps(SEED)
    for split in COUNTS:
        steps = 50 if split == "test" else 110
        for d in scenario_dirs(root, split):
            sc = av2_mf.load_argoverse_scenario_parquet(d / f"scenario_{d.name}.parquet")
            assert sc.scenario_id == d.name and len(sc.timestamps_ns) == steps
            assert np.allclose(np.diff(sc.timestamps_ns), 1e8)
            tracks = {t.track_id: t for t in sc.tracks}
            focal = tracks[sc.focal_track_id]
            assert focal.category == TrackCategory.FOCAL_TRACK
            assert [s.timestep for s in focal.object_states] == list(range(steps))
            assert [s.observed for s in focal.object_states] == [t < 50 for t in range(steps)]
            av = tracks["AV"]
            assert av.category == TrackCategory.UNSCORED_TRACK and len(av.object_states) == steps
            assert {t.object_type.value for t in sc.tracks} == {"vehicle"}
            for t in sc.tracks:
                n = len(t.object_states)
                if t.track_id not in ("AV", sc.focal_track_id):
                    assert (t.category == TrackCategory.TRACK_FRAGMENT) == (n < steps)
            static_map = ArgoverseStaticMap.from_json(d / f"log_map_archive_{d.name}.json")
            city = maps[sc.city_name]
            assert sc.map_id in (10316, 10314)
            for lane_id, seg in static_map.vector_lane_segments.items():
                mine = city.segment(lane_id)
                assert seg.successors == list(mine.successors)
                assert seg.predecessors == list(mine.predecessors)
                assert seg.left_neighbor_id == mine.l_neighbor_id
                assert seg.right_neighbor_id == mine.r_neighbor_id
                assert seg.is_intersection == mine.is_intersection
                # av2's centerline (boundary midline) is the city lane's centerline again, up to
                # rounding on road lanes; on the curved connectors av2 pairs boundary points by
                # arc-length fraction, which drifts where the curvature varies (≤ 0.18 m here)
                ctr = static_map.get_lane_segment_centerline(lane_id)[:, :2]
                off = polyline_distance(ctr, mine.centerline).max()
                assert off < (0.25 if mine.is_intersection else 0.02), (lane_id, off)
                assert np.abs(ctr[[0, -1]] - mine.centerline[[0, -1]]).max() < 0.02


def test_local_map_holds_exactly_the_lanes_within_150_m_of_the_agent(root: Path) -> None:
    maps = city_maps(SEED)
    for d in scenario_dirs(root, "val")[:3]:
        df = pq.read_table(d / f"scenario_{d.name}.parquet").to_pandas()
        city = maps[df.city[0]]
        focal = df[(df.track_id == df.focal_track_id[0]) & (df.timestep == 49)]
        centre = focal[["position_x", "position_y"]].to_numpy()[0]
        dist = np.array([polyline_distance(centre[None], city.centerline(r))[0]
                         for r in range(city.num_lanes)])
        want = set(city.lane_ids[dist <= 150.0].tolist())
        doc = json.loads((d / f"log_map_archive_{d.name}.json").read_text())
        assert {lane["id"] for lane in doc["lane_segments"].values()} == want
        assert 0 < len(want) < city.num_lanes


def test_velocity_and_heading_follow_the_positions(root: Path) -> None:
    checked = 0
    for d in scenario_dirs(root, "train")[:6]:
        df = pq.read_table(d / f"scenario_{d.name}.parquet").to_pandas()
        for _, t in df.groupby("track_id"):
            step = t.timestep.to_numpy()
            xy = t[["position_x", "position_y"]].to_numpy()
            inner = np.flatnonzero((step[2:] - step[:-2]) == 2) + 1  # both neighbours observed
            if inner.size == 0:
                continue
            diff = (xy[inner + 1] - xy[inner - 1]) / 0.2  # central differences, m/s
            vel = t[["velocity_x", "velocity_y"]].to_numpy()[inner]
            assert np.abs(vel - diff).max() < 0.5  # measurement noise only
            fast = np.linalg.norm(diff, axis=1) > 5.0  # noise: < 1° of direction
            ang = np.arctan2(diff[fast, 1], diff[fast, 0]) - t.heading.to_numpy()[inner][fast]
            assert np.degrees(np.abs((ang + np.pi) % (2 * np.pi) - np.pi)).max(initial=0) < 5.0
            checked += int(fast.sum())
    assert checked > 1000


def test_validate_preprocess_and_ground_truth(root: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    assert main(["validate", str(root)]) == 0
    assert "(argoverse2)" in capsys.readouterr().out
    params = PreprocessParams(out=str(tmp_path / "shards"), shard_size=8)
    truth: dict[str, set[int]] = {}
    with (root / "ground_truth.csv").open(newline="") as f:
        for row in csv.DictReader(f):
            assert int(row["seq_id"]) == scenario_seq_id(row["scenario_id"])
            assert (root / row["split"] / row["scenario_id"]).is_dir()
            truth.setdefault(row["split"], set()).add(int(row["seq_id"]))
    for split, n in COUNTS.items():
        report = preprocess_split(root, split, params, workers=1, progress=False)
        assert report.metrics()["scenes"] == n
        folder = tmp_path / "shards" / split
        layout = shard_layout(shard_paths(folder)[0])
        assert (layout.obs_steps, layout.future_steps) == (50, 60)
        scenes = list(iter_scenes(folder, ["future_valid"]))
        assert {int(s["seq_id"]) for s in scenes} == truth[split]
        if split != "test":  # the AGENT's whole 6 s future is there
            assert all(s["future_valid"][0].all() for s in scenes)


def test_v1_default_is_unchanged_by_the_format_switch(tmp_path: Path) -> None:
    counts = {"train": 3, "val": 2, "test": 1}
    generate_dataset(tmp_path / "a", "tiny", 1, counts, workers=1)
    generate_dataset(tmp_path / "b", "tiny", 1, counts, workers=1, data_format="argoverse1")
    assert tree_hash(tmp_path / "a") == tree_hash(tmp_path / "b")
    assert (tmp_path / "a" / "map_files").is_dir() and (tmp_path / "a" / "train/data").is_dir()


# ---- traffic at the Argoverse 2 horizon ------------------------------------------------------


def test_av2_horizon_is_the_adapters() -> None:
    assert (AV2_HORIZON.obs_steps, AV2_HORIZON.pred_steps) == (
        av2_scenario.OBS_STEPS, av2_scenario.PRED_STEPS)


@pytest.fixture(scope="module")
def forced() -> dict:
    gen = TrafficGenerator(four_way_intersection(), PROFILES["dense"].traffic, AV2_HORIZON)
    rng = np.random.default_rng(21)
    return {m: [gen.scene(i, 110, rng, maneuver=m) for i in range(25)] for m in Maneuver}


def test_agent_maneuvers_hold_at_the_6_s_endpoint(forced: dict) -> None:
    for m, scenes in forced.items():
        for scene in scenes:
            steps, xy = scene.sequence.track_xy(0)
            assert np.array_equal(steps, np.arange(110))
            v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.1
            assert v.max() <= 20.5
            x, y = scene_endpoint(xy, 50)
            angle = np.degrees(np.arctan2(y, x))
            if m == Maneuver.TURN_LEFT:
                assert angle >= 22.0
            elif m == Maneuver.TURN_RIGHT:
                assert angle <= -22.0
            else:
                assert abs(angle) <= 18.0
                if m in LONGITUDINAL_X_6S:
                    lo, hi = LONGITUDINAL_X_6S[m]
                    assert lo <= x <= hi
    bands = sorted(LONGITUDINAL_X_6S.values())
    assert all(a[1] < b[0] for a, b in zip(bands, bands[1:], strict=False))
