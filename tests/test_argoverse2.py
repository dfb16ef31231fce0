"""Argoverse 2: the real scenario and maps of tests/data/av2/ (see its README) read exactly as
the official av2 package reads them, the lane-graph builder on real maps, the dataset adapter
(folders and the released per-split tar archives), and validate / preprocess on bad inputs."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ssl_lanes.cli import main
from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.pipeline.argoverse2.dataset import Argoverse2Dataset
from ssl_lanes.pipeline.argoverse2.map_json import parse_log_map
from ssl_lanes.pipeline.argoverse2.scenario import parse_scenario, scenario_seq_id
from ssl_lanes.pipeline.datasets import detect_format, open_dataset
from ssl_lanes.pipeline.preprocess import PreprocessConfig, build_lane_graph
from ssl_lanes.pipeline.shards import V1_LAYOUT, ShardLayout, iter_scenes, shard_layout
from ssl_lanes.pipeline.types import (
    Av2City,
    Av2ObjectType,
    ObjectType,
    TrackCategory,
    TurnDirection,
)

av2_mf = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
from av2.map.map_api import ArgoverseStaticMap  # noqa: E402

DATA = Path(__file__).parent / "data" / "av2"
SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SCENARIO_DIR = DATA / "forecasting" / SCENARIO_ID
SCENARIO = SCENARIO_DIR / f"scenario_{SCENARIO_ID}.parquet"
SCENARIO_MAP = SCENARIO_DIR / f"log_map_archive_{SCENARIO_ID}.json"
MAPS = sorted((DATA / "maps").glob("log_map_archive_*.json"))
ALL_MAPS = [SCENARIO_MAP, *MAPS]


def make_root(root: Path, splits: tuple[str, ...] = ("train", "val", "test")) -> Path:
    """A released-layout AV2 root holding the real scenario in each split; the test split's
    copy keeps the observed steps only, as the released test split does."""
    for split in splits:
        dst = root / split / SCENARIO_ID
        shutil.copytree(SCENARIO_DIR, dst)
        if split == "test":
            table = pq.read_table(SCENARIO)
            observed = table.filter(pa.compute.less(table.column("timestep"), 50))
            pq.write_table(observed, dst / SCENARIO.name)
    return root


def rewrite_scenario(root: Path, split: str, edit) -> Path:
    path = root / split / SCENARIO_ID / SCENARIO.name
    pq.write_table(edit(pq.read_table(path)), path)
    return path


# ------------------------------------------------------------------------------------------
# Readers against the av2 package


def test_scenario_reads_like_av2() -> None:
    seq = parse_scenario(SCENARIO.read_bytes(), str(SCENARIO), SCENARIO_ID)
    scenario = av2_mf.load_argoverse_scenario_parquet(SCENARIO)
    tracks = {t.track_id: t for t in scenario.tracks}
    assert seq.track_ids[0] == scenario.focal_track_id  # the focal track is the AGENT
    assert sorted(seq.track_ids[1:]) == list(seq.track_ids[1:])
    assert set(seq.track_ids) == set(tracks)
    assert seq.city is Av2City(scenario.city_name)
    assert seq.scene_attrs == {"scenario_id": scenario.scenario_id}
    assert seq.seq_id == scenario_seq_id(scenario.scenario_id) >= 0
    np.testing.assert_allclose(seq.timestamps * 1e9, scenario.timestamps_ns, rtol=1e-15)
    for k, tid in enumerate(seq.track_ids):
        steps, xy = seq.track_xy(k)
        track = tracks[tid]
        assert steps.tolist() == [s.timestep for s in track.object_states]
        assert np.array_equal(xy, np.array([s.position for s in track.object_states]))
        assert Av2ObjectType(seq.track_attrs["object_classes"][k]).name.lower() == \
            track.object_type.value
        assert seq.track_attrs["categories"][k] == track.category.value
        role = (ObjectType.AGENT if k == 0 else ObjectType.AV if tid == "AV"
                else ObjectType.OTHERS)
        assert seq.object_types[k] == role
    assert seq.track_attrs["categories"][0] == TrackCategory.FOCAL_TRACK
    assert seq.num_steps == 110


@pytest.mark.parametrize("path", ALL_MAPS, ids=lambda p: p.name[16:24])
def test_map_reads_like_av2(path: Path) -> None:
    """Centerlines are av2's boundary midlines to the last bit; topology is av2's, mirrored."""
    city_map = parse_log_map(path.read_bytes(), str(path), Av2City.MIAMI)
    oracle = ArgoverseStaticMap.from_json(path)
    lanes = oracle.vector_lane_segments
    assert city_map.lane_ids.tolist() == sorted(lanes)
    mirrored = 0
    for seg in city_map.segments:
        lane = lanes[seg.id]
        assert np.array_equal(seg.centerline, oracle.get_lane_segment_centerline(seg.id)[:, :2])
        assert seg.is_intersection == lane.is_intersection and not seg.has_traffic_control
        assert (seg.l_neighbor_id, seg.r_neighbor_id) == (lane.left_neighbor_id,
                                                          lane.right_neighbor_id)
        # the links av2 lists, as written, then the mirror of the other ends' links
        assert list(seg.predecessors[:len(lane.predecessors)]) == lane.predecessors
        assert list(seg.successors[:len(lane.successors)]) == lane.successors
        extra_pre = seg.predecessors[len(lane.predecessors):]
        extra_suc = seg.successors[len(lane.successors):]
        assert all(seg.id in lanes[j].successors for j in extra_pre)
        assert all(seg.id in lanes[j].predecessors for j in extra_suc)
        mirrored += len(extra_pre) + len(extra_suc)
        if seg.turn_direction != TurnDirection.NONE:
            assert seg.is_intersection
    if path == SCENARIO_MAP:
        assert mirrored == 0  # the forecasting map lists both ends already
    else:
        assert mirrored > 0  # the sensor-dataset maps do not


# ------------------------------------------------------------------------------------------
# Lane graph on the real maps


@pytest.mark.parametrize("path", ALL_MAPS, ids=lambda p: p.name[16:24])
def test_lane_graph_invariants_on_real_maps(path: Path) -> None:
    city_map = parse_log_map(path.read_bytes(), str(path), Av2City.PITTSBURGH)
    cfg = PreprocessConfig(pred_range=(-60.0, 60.0, -60.0, 60.0), obs_steps=50, future_steps=60)
    rng = np.random.default_rng(0)
    rows = rng.choice(city_map.num_lanes, size=min(6, city_map.num_lanes), replace=False)
    for row in rows:
        c = city_map.centerline(int(row))
        graph = build_lane_graph(city_map, c[4], float(rng.uniform(-np.pi, np.pi)), cfg)
        assert graph.num_lanes > 0 and graph.num_nodes == 9 * graph.num_lanes
        pre, suc = graph.pre_pairs, graph.suc_pairs
        # pre/suc mirror: lane j precedes i exactly when i succeeds j
        assert sorted(map(tuple, pre.tolist())) == sorted(map(tuple, suc[:, ::-1].tolist()))
        for k in range(len(graph.pre)):  # node level too, at every dilation
            assert np.array_equal(np.sort(graph.pre[k].view("i4,i4"), axis=0).view("i4"),
                                  np.sort(graph.suc[k][:, ::-1].copy().view("i4,i4"),
                                          axis=0).view("i4"))
        ids = graph.lane_ids
        for side, pairs, edges in (("l", graph.left_pairs, graph.left),
                                   ("r", graph.right_pairs, graph.right)):
            for i, j in pairs.tolist():  # neighbours exist, and are the map's
                seg = city_map.segment(int(ids[i]))
                assert (seg.l_neighbor_id if side == "l" else seg.r_neighbor_id) == ids[j]
            # node edges go to a node of the neighbour lane or of its predecessors/successors
            for u, v in edges.tolist():
                a, b = graph.lane_idcs[u], graph.lane_idcs[v]
                nbrs = {j for i, j in pairs.tolist() if i == a}
                near = nbrs | {j for i, j in np.concatenate([pre, suc]).tolist() if i in nbrs}
                assert b in near
                assert np.linalg.norm(graph.ctrs[u] - graph.ctrs[v]) < cfg.cross_dist
            assert len(set(edges[:, 0].tolist())) == len(edges)  # at most one per node
        turning = graph.turn.any(axis=1)
        assert graph.intersect[turning].all()


# ------------------------------------------------------------------------------------------
# The adapter: layout detection, folders and archives


def test_format_is_detected_by_layout(tmp_path: Path) -> None:
    av2 = make_root(tmp_path / "av2", ("val",))
    assert detect_format(av2) == "argoverse2"
    assert isinstance(open_dataset(av2), Argoverse2Dataset)
    assert detect_format(tmp_path / "empty") == "argoverse1"
    (av2 / "map_files").mkdir()
    with pytest.raises(ConfigError, match="both Argoverse v1 and Argoverse 2"):
        detect_format(av2)
    assert open_dataset(av2, "argoverse2").format == "argoverse2"


def _tar(root: Path, split: str, prefix: str = "") -> Path:
    tarball = root / f"{split}.tar"
    with tarfile.open(tarball, "w") as tar:
        tar.add(root / split, arcname=f"{prefix}{split}")
    shutil.rmtree(root / split)
    return tarball


@pytest.mark.parametrize("prefix", ["", "./"])
def test_archive_split_gives_the_folder_split_shards(tmp_path: Path, prefix: str) -> None:
    folder = make_root(tmp_path / "folder", ("val",))
    archive = make_root(tmp_path / "archive", ("val",))
    _tar(archive, "val", prefix)
    for root in (folder, archive):
        assert main(["preprocess", "--root", str(root), "--split", "val", "--workers", "1",
                     "--out", str(root / "shards")]) == 0
    a, b = (sorted((r / "shards" / "val").glob("part-*.parquet")) for r in (folder, archive))
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]


def test_truncated_archive_is_one_error(tmp_path: Path) -> None:
    root = make_root(tmp_path / "r", ("val",))
    tarball = _tar(root, "val")
    tarball.write_bytes(tarball.read_bytes()[:60_000])
    report_rc = main(["validate", str(root)])
    assert report_rc == 1
    with pytest.raises(DataError, match="corrupt or truncated archive"):
        list(Argoverse2Dataset(root).iter_raw("val"))


# ------------------------------------------------------------------------------------------
# validate and preprocess on good and bad roots


def test_validate_real_root(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_root(tmp_path / "r")
    assert main(["validate", str(root)]) == 0
    out = capsys.readouterr().out
    assert "(argoverse2)" in out and "val: 1 valid sequences (austin 1)" in out
    assert "test: 1 valid sequences" in out and out.rstrip().endswith("OK")


def _drop_column(t: pa.Table) -> pa.Table:
    return t.drop_columns(["focal_track_id"])


def _no_focal(t: pa.Table) -> pa.Table:
    i = t.schema.get_field_index("focal_track_id")
    return t.set_column(i, "focal_track_id", pa.array(["999999"] * t.num_rows))


def _two_cities(t: pa.Table) -> pa.Table:
    i = t.schema.get_field_index("city")
    cities = ["austin"] * (t.num_rows - 1) + ["miami"]
    return t.set_column(i, "city", pa.array(cities))


def _bad_position(t: pa.Table) -> pa.Table:
    i = t.schema.get_field_index("position_x")
    x = t.column("position_x").to_numpy().copy()
    x[7] = np.nan
    return t.set_column(i, "position_x", pa.array(x))


def _duplicate_row(t: pa.Table) -> pa.Table:
    return pa.concat_tables([t, t.slice(3, 1)])


SCENARIO_EDITS = {
    "missing column": (_drop_column, "missing column(s) focal_track_id"),
    "no focal track": (_no_focal, "no focal track: focal_track_id '999999' has no rows"),
    "two cities": (_two_cities, "city has 2 distinct values"),
    "bad position": (_bad_position, "row 7: position (nan"),
    "duplicate row": (_duplicate_row, "has two rows at timestep 3"),
}


def _expect_one_line(root: Path, path: Path, message: str,
                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", str(root)]) == 1
    out = capsys.readouterr().out
    problems = [line.strip() for line in out.splitlines() if line.startswith("    ")]
    assert problems == [f"{path}: {problems[0].split(': ', 1)[1]}"]
    assert message in problems[0]
    assert "FAILED: 1 problem(s)" in out
    out_dir = root.parent / "shards"
    assert main(["preprocess", "--root", str(root), "--split", "val", "--workers", "1",
                 "--out", str(out_dir)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines()
           if line.strip() and "scene/s" not in line]
    assert len(err) == 1 and str(path) in err[0] and message in err[0]
    assert err[0].startswith("ssl-lanes preprocess: error: ")
    assert not (out_dir / "val").exists()


@pytest.mark.parametrize("case", SCENARIO_EDITS)
def test_bad_scenario_is_one_line(tmp_path: Path, case: str,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    root = make_root(tmp_path / "r", ("val",))
    edit, message = SCENARIO_EDITS[case]
    path = rewrite_scenario(root, "val", edit)
    _expect_one_line(root, path, message, capsys)


@pytest.mark.parametrize("source,keep,message", [
    (SCENARIO_MAP, 5000, "not valid JSON (truncated or corrupt?)"),
    (SCENARIO, 4000, "not a readable Parquet file"),
], ids=["map-json", "scenario-parquet"])
def test_truncated_file_is_one_line(tmp_path: Path, source: Path, keep: int, message: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    root = make_root(tmp_path / "r", ("val",))
    path = root / "val" / SCENARIO_ID / source.name
    path.write_bytes(source.read_bytes()[:keep])
    _expect_one_line(root, path, message, capsys)


def test_scenario_folder_without_its_map_is_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = make_root(tmp_path / "r", ("val",))
    (root / "val" / SCENARIO_ID / SCENARIO_MAP.name).unlink()
    _expect_one_line(root, root / "val" / SCENARIO_ID,
                     f"scenario folder without its map {SCENARIO_MAP.name}", capsys)


def test_map_lane_without_boundary_is_one_line(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    root = make_root(tmp_path / "r", ("val",))
    path = root / "val" / SCENARIO_ID / SCENARIO_MAP.name
    doc = json.loads(SCENARIO_MAP.read_bytes())
    key = next(iter(doc["lane_segments"]))
    del doc["lane_segments"][key]["right_lane_boundary"]
    path.write_text(json.dumps(doc))
    _expect_one_line(root, path, f"lane segment {key}: missing right_lane_boundary", capsys)


def test_scenario_id_must_match_its_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="differs from the file name"):
        parse_scenario(SCENARIO.read_bytes(), "x.parquet", "another-id")


def test_on_error_skip_lists_the_bad_scenario(tmp_path: Path) -> None:
    root = make_root(tmp_path / "r", ("val",))
    second = root / "val" / "1b2c"
    second.mkdir()
    (second / "scenario_1b2c.parquet").write_bytes(b"not parquet")
    (second / "log_map_archive_1b2c.json").write_bytes(SCENARIO_MAP.read_bytes())
    params = tmp_path / "params.yaml"
    params.write_text("preprocess:\n  on_error: skip\n")
    out = tmp_path / "shards"
    assert main(["--params", str(params), "preprocess", "--root", str(root), "--split", "val",
                 "--workers", "1", "--out", str(out)]) == 0
    report = json.loads((out / "val" / "report.json").read_text())
    assert report["scenes"] == 1
    assert report["skipped"] == [{"source": "scenario_1b2c.parquet",
                                  "reason": report["skipped"][0]["reason"]}]
    assert "not a readable Parquet file" in report["skipped"][0]["reason"]


def test_av2_shards_carry_horizons_and_track_attributes(tmp_path: Path) -> None:
    """Shards of the real scenario: 50/60-step items, per-actor AV2 type and category, the
    scenario id; identical bytes for 1 and 2 worker processes; v1 shards carry no layout keys."""
    root = make_root(tmp_path / "r", ("val", "test"))
    outs = []
    for workers in (1, 2):
        out = tmp_path / f"shards{workers}"
        for split in ("val", "test"):
            assert main(["preprocess", "--root", str(root), "--split", split, "--workers",
                         str(workers), "--out", str(out)]) == 0
        outs.append(out)
    for split in ("val", "test"):
        a, b = ((o / split / "part-00000.parquet").read_bytes() for o in outs)
        assert a == b
    layout = shard_layout(outs[0] / "val" / "part-00000.parquet")
    assert layout == ShardLayout(50, 60, ("scenario_id",), ("object_classes", "categories"))
    seq = parse_scenario(SCENARIO.read_bytes(), str(SCENARIO), SCENARIO_ID)
    scene = next(iter_scenes(outs[0] / "val"))
    kept = [seq.track_ids.index(t) for t in scene["track_ids"]]
    assert kept[0] == 0 and scene["scenario_id"] == SCENARIO_ID
    assert scene["feats"].shape == (len(kept), 50, 3)
    assert scene["future"].shape == (len(kept), 60, 2)
    assert scene["future_valid"].shape == (len(kept), 60)
    assert scene["categories"].tolist() == seq.track_attrs["categories"][kept].tolist()
    assert scene["object_classes"].tolist() == seq.track_attrs["object_classes"][kept].tolist()
    assert scene["object_types"][0] == ObjectType.AGENT
    # the scene frame: the focal track at step 49 is the origin, moving along +x
    pos, valid = seq.dense()
    np.testing.assert_allclose(scene["orig"], pos[0, 49])
    assert scene["ctrs"][0].tolist() == [0.0, 0.0] and scene["feats"][0, -1, 0] > 0
    test_scene = next(iter_scenes(outs[0] / "test"))
    assert "future" not in test_scene and test_scene["feats"].shape[1:] == (50, 3)
    assert np.array_equal(test_scene["feats"], scene["feats"])  # same history as val
    v1 = pq.ParquetFile(outs[0] / "val" / "part-00000.parquet").schema_arrow.metadata
    assert v1[b"ssl_lanes.obs_steps"] == b"50"
    assert V1_LAYOUT.schema().metadata == {b"ssl_lanes.shard_schema_version": b"1"}
