"""Vector-map XML, lane table JSON/npy, city-map loading and the bbox lane query."""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from ssl_lanes.errors import DataError
from ssl_lanes.pipeline.argoverse import map_files as mf
from ssl_lanes.pipeline.types import City, CityMap, LaneSegment, TurnDirection, halluc_bbox


def same_segments(a: list[LaneSegment] | tuple, b: list[LaneSegment] | tuple) -> None:
    assert [s.id for s in a] == [s.id for s in b]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.centerline, y.centerline)
        assert (x.has_traffic_control, x.turn_direction, x.is_intersection, x.l_neighbor_id,
                x.r_neighbor_id, x.predecessors, x.successors) == (
            y.has_traffic_control, y.turn_direction, y.is_intersection, y.l_neighbor_id,
            y.r_neighbor_id, y.predecessors, y.successors)


def random_segments(rng: np.random.Generator, n: int) -> list[LaneSegment]:
    segs = []
    for i in range(n):
        start = rng.uniform(-500, 500, 2)
        pts = start + np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 12)), 2)), axis=0)
        segs.append(LaneSegment(
            id=int(1000 + 3 * i), centerline=pts, has_traffic_control=bool(rng.random() < 0.3),
            turn_direction=TurnDirection(int(rng.integers(0, 3))),
            is_intersection=bool(rng.random() < 0.2),
            l_neighbor_id=None if rng.random() < 0.5 else int(1000 + 3 * rng.integers(n)),
            r_neighbor_id=None if rng.random() < 0.5 else int(1000 + 3 * rng.integers(n)),
            predecessors=tuple(int(1000 + 3 * j) for j in rng.integers(n, size=rng.integers(3))),
            successors=tuple(int(1000 + 3 * j) for j in rng.integers(n, size=rng.integers(3)))))
    return segs


def test_xml_round_trip_exact_and_byte_identical(tmp_path: Path, tiny_segments) -> None:
    segs = tiny_segments + random_segments(np.random.default_rng(0), 50)
    p1, p2 = tmp_path / "a.xml", tmp_path / "b.xml"
    mf.write_vector_map(p1, segs)
    back = mf.read_vector_map(p1)
    same_segments(back, segs)
    mf.write_vector_map(p2, back)
    assert p1.read_bytes() == p2.read_bytes()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    (tmp_path / "plain").write_bytes(b"")  # atomic writes keep the umask's permissions
    assert p1.stat().st_mode == (tmp_path / "plain").stat().st_mode


def test_xml_layout_matches_argoverse_loader(tmp_path: Path, tiny_segments) -> None:
    """Shared points are one node, nodes come first, tags as argoverse-api reads them."""
    path = tmp_path / "m.xml"
    mf.write_vector_map(path, tiny_segments)
    root = ET.parse(path).getroot()
    assert root.tag == "ArgoverseVectorMap"
    tags = [c.tag for c in root]
    assert tags == ["node"] * tags.count("node") + ["way"] * len(tiny_segments)
    distinct = {(x, y) for s in tiny_segments for x, y in s.centerline.tolist()}
    assert tags.count("node") == len(distinct) == 10  # of 13 points: 3 are shared
    nodes = {int(n.get("id")): (float(n.get("x")), float(n.get("y"))) for n in root.iter("node")}
    way = root.findall("way")[3]
    assert way.get("lane_id") == "13"
    kv = [(e.get("k"), e.get("v")) for e in way if e.tag == "tag"]
    assert kv == [("has_traffic_control", "False"), ("turn_direction", "LEFT"),
                  ("is_intersection", "True"), ("l_neighbor_id", "None"),
                  ("r_neighbor_id", "999"), ("predecessor", "11")]
    pts = [nodes[int(e.get("ref"))] for e in way if e.tag == "nd"]
    assert pts == [(20.0, 0.125), (25.0, 5.0), (25.5, 12.75)]


WAY = ('<way lane_id="{id}"><tag k="has_traffic_control" v="False" />'
       '<tag k="turn_direction" v="{turn}" /><tag k="is_intersection" v="{inter}" />'
       '<tag k="l_neighbor_id" v="{left}" /><tag k="r_neighbor_id" v="None" />'
       '{nds}{extra}</way>')
NODES = '<node id="1" x="0.0" y="0.0" /><node id="2" x="1.5" y="0" />\n'


def way(id: int = 5, turn: str = "NONE", inter: str = "False", left: str = "None",
        nds: str = '<nd ref="1" /><nd ref="2" />', extra: str = "") -> str:
    return WAY.format(id=id, turn=turn, inter=inter, left=left, nds=nds, extra=extra)


def doc(body: str) -> str:
    return f"<ArgoverseVectorMap>\n{body}\n</ArgoverseVectorMap>\n"


@pytest.mark.parametrize(("text", "needle"), [
    (doc(NODES + way())[:-30], "malformed XML at line 3"),
    ("", "malformed XML at line 1"),
    ("<Other />", "root element is <Other>"),
    (doc(NODES + "<relation />"), "unknown element <relation>"),
    (doc(NODES + way(nds='<nd ref="1" /><nd ref="7" />')), "lane 5 cites node 7"),
    (doc(way() + NODES), "lane 5 cites node 1"),
    (doc(NODES + way(nds='<nd ref="1" />')), "1 point(s)"),
    (doc(NODES + way() + way()), "duplicate lane id 5"),
    (doc(NODES + NODES), "duplicate node id 1"),
    (doc('<node id="1" x="nan" y="0" />'), "finite x, y"),
    (doc(NODES + way(turn="UTURN")), "turn_direction is 'UTURN'"),
    (doc(NODES + way(inter="yes")), "is_intersection is 'yes'"),
    (doc(NODES + way(left="seven")), "l_neighbor_id is 'seven'"),
    (doc(NODES + way().replace('<tag k="r_neighbor_id" v="None" />', "")),
     "missing tag(s) r_neighbor_id"),
    (doc(NODES + way(extra='<tag k="turn_direction" v="LEFT" />')), "given twice"),
    (doc(NODES + way(extra='<tag k="speed" v="3" />')), "unknown tag k='speed'"),
    (doc(NODES + way(extra='<tag k="successor" v="x" />')), "successor 'x' is not an integer"),
    (doc(NODES + way().replace('lane_id="5"', 'lane_id="a"')), "integer lane_id"),
    (doc(NODES + way().replace('lane_id="5"', f'lane_id="{2**63}"')), "integer lane_id (int64)"),
    (doc(NODES + way(extra=f'<tag k="successor" v="{-2**63 - 1}" />')),
     "is not an integer lane id (int64)"),
    (doc('<node id="1" x="2e6" y="0" />'), "node 1 at (2000000.0, 0.0) is outside the plausible"),
])
def test_bad_xml_raises_data_error(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    path.write_text(text)
    with pytest.raises(DataError) as info:
        mf.read_vector_map(path)
    assert path.name in str(info.value)
    assert needle in info.value.problem


def test_reader_accepts_height_and_plain_layout(tmp_path: Path) -> None:
    path = tmp_path / "m.xml"
    path.write_text(doc('<node id="1" x="0.0" y="0.0" height="3.5" />'
                        '<node id="2" x="1.5" y="0" />'
                        + way(extra='<tag k="predecessor" v="3" /><tag k="predecessor" v="4" />')))
    (seg,) = mf.read_vector_map(path)
    np.testing.assert_array_equal(seg.centerline, [[0.0, 0.0], [1.5, 0.0]])
    assert seg.predecessors == (3, 4) and seg.successors == ()


def test_table_round_trip(tmp_path: Path) -> None:
    ids = np.array([9604854, 5, 77, 123456789012], dtype=np.int64)
    bbox = np.random.default_rng(1).uniform(0, 1, (4, 4)).cumsum(axis=1)
    mf.write_table_index(tmp_path / "t.json", ids)
    mf.write_bbox_table(tmp_path / "b.npy", bbox)
    np.testing.assert_array_equal(mf.read_table_index(tmp_path / "t.json"), ids)
    np.testing.assert_array_equal(mf.read_bbox_table(tmp_path / "b.npy"), bbox)
    assert json.loads((tmp_path / "t.json").read_text()) == {
        "0": 9604854, "1": 5, "2": 77, "3": 123456789012}


@pytest.mark.parametrize(("text", "needle"), [
    ("[1, 2]", "expected a JSON object"),
    ('{"0": 1, "2": 3}', "key '2' is not a row index"),
    ('{"0": 1, "01": 3}', "key '01' is not a row index"),
    ('{"0": 1.5}', "is not an integer"),
    ('{"0": true}', "is not an integer"),
    ('{"0": 4, "1": 4}', "lane id 4 appears in more than one row"),
    ('{"0": 4', "invalid JSON"),
    ('{"0": ' + str(2**63) + '}', "is not an integer (int64)"),
    ("[" * 100_000 + "]" * 100_000, "invalid JSON: nested too deeply"),
])
def test_bad_table_index(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "PIT_10314_tableidx_to_laneid_map.json"
    path.write_text(text)
    with pytest.raises(DataError) as info:
        mf.read_table_index(path)
    assert path.name in str(info.value) and needle in info.value.problem


@pytest.mark.parametrize(("array", "needle"), [
    (np.zeros((3, 5)), "shape (3, 5)"),
    (np.zeros(4), "shape (4,)"),
    (np.zeros((2, 4), dtype=np.int64), "dtype int64"),
    (np.array([[0.0, 0.0, -1.0, 1.0]]), "row 0 is not a finite"),
    (np.array([[0.0, 0.0, 1.0, 1.0], [0.0, np.nan, 1.0, 1.0]]), "row 1 is not a finite"),
])
def test_bad_bbox_table(tmp_path: Path, array: np.ndarray, needle: str) -> None:
    path = tmp_path / "PIT_10314_halluc_bbox_table.npy"
    np.save(path, array)
    with pytest.raises(DataError) as info:
        mf.read_bbox_table(path)
    assert path.name in str(info.value) and needle in info.value.problem


def test_map_without_tables_builds_them_from_xml(tmp_path: Path, tiny_segments) -> None:
    xml, js, npy = mf.map_paths(tmp_path, City.MIA)
    mf.write_vector_map(xml, tiny_segments)
    city_map = mf.load_city_map(tmp_path, City.MIA)
    assert city_map.lane_ids.tolist() == [s.id for s in tiny_segments]
    expected = np.array([halluc_bbox(s.centerline) for s in tiny_segments])
    np.testing.assert_array_equal(city_map.halluc_bbox, expected)
    # The half-width is 1.9 m: lane 20 runs along x, so its box is y = 3.8 ± 1.9.
    np.testing.assert_allclose(city_map.halluc_bbox[4], [0.0, 1.9, 10.0, 5.7])
    assert not js.exists() and not npy.exists()


def test_tables_fix_row_order_and_round_trip(tmp_path: Path, tiny_segments) -> None:
    order = [3, 0, 4, 1, 2]
    bbox = np.arange(20, dtype=np.float64).reshape(5, 4) * [1, 1, 10, 10]
    written = CityMap(city=City.PIT, segments=tuple(tiny_segments[i] for i in order),
                      halluc_bbox=bbox)
    mf.write_map_files(tmp_path, written)
    xml, js, npy = mf.map_paths(tmp_path, City.PIT)
    # Rewrite the XML in another way order: rows must still follow the JSON.
    mf.write_vector_map(xml, tiny_segments)
    city_map = mf.load_city_map(tmp_path, City.PIT)
    assert city_map.lane_ids.tolist() == [tiny_segments[i].id for i in order]
    same_segments(city_map.segments, written.segments)
    np.testing.assert_array_equal(city_map.halluc_bbox, bbox)
    assert city_map.source == str(xml.resolve())


def _write_pair(tmp_path: Path, segs, ids, bbox) -> tuple[Path, Path, Path]:
    xml, js, npy = mf.map_paths(tmp_path, City.PIT)
    mf.write_vector_map(xml, segs)
    mf.write_table_index(js, ids)
    mf.write_bbox_table(npy, bbox)
    return xml, js, npy


@pytest.mark.parametrize(("ids", "rows", "culprit", "needle"), [
    ([10, 11, 12, 13, 20, 21], 6, "json", "1 lane id(s) not in"),
    ([10, 11, 12, 13], 4, "json", "1 lane id(s) of pruned_argoverse_PIT_10314"),
    ([10, 11, 12, 13, 20], 4, "npy", "4 rows but PIT_10314_tableidx"),
])
def test_table_pair_disagreeing_with_xml(tmp_path: Path, tiny_segments, ids, rows, culprit,
                                         needle) -> None:
    xml, js, npy = _write_pair(tmp_path, tiny_segments, ids, np.zeros((rows, 4)))
    with pytest.raises(DataError) as info:
        mf.load_city_map(tmp_path, City.PIT)
    assert info.value.path == str({"json": js, "npy": npy}[culprit].resolve())
    assert needle in info.value.problem


@pytest.mark.parametrize("remove", ["json", "npy", "xml"])
def test_missing_map_file(tmp_path: Path, tiny_segments, remove: str) -> None:
    paths = dict(zip(("xml", "json", "npy"), _write_pair(
        tmp_path, tiny_segments, [s.id for s in tiny_segments], np.zeros((5, 4))), strict=True))
    paths[remove].unlink()
    with pytest.raises(DataError) as info:
        mf.load_city_map(tmp_path, City.PIT)
    assert paths[remove].name in str(info.value) and "missing" in info.value.problem


def test_city_map_parsed_once_per_process(tmp_path: Path, tiny_segments, monkeypatch) -> None:
    calls = []
    real = mf.read_vector_map
    monkeypatch.setattr(mf, "read_vector_map", lambda p: calls.append(p) or real(p))
    mf.write_map_files(tmp_path, CityMap.from_segments(City.MIA, tiny_segments))
    first = mf.load_city_map(tmp_path, City.MIA)
    assert mf.load_city_map(tmp_path / "." / "", "MIA") is first
    assert len(calls) == 1
    xml = mf.map_paths(tmp_path, City.MIA)[0]
    os.utime(xml, ns=(xml.stat().st_mtime_ns + 10**9,) * 2)
    assert mf.load_city_map(tmp_path, City.MIA) is not first
    assert len(calls) == 2


def test_rows_in_box_equals_brute_force() -> None:
    rng = np.random.default_rng(7)
    segs = random_segments(rng, 400)
    city_map = CityMap.from_segments(City.MIA, segs)
    boxes = [halluc_bbox(s.centerline) for s in segs]
    for _ in range(200):
        x0, y0 = rng.uniform(-600, 600, 2)
        w, h = rng.uniform(0, 150, 2)
        expected = [r for r, (a, b, c, d) in enumerate(boxes)
                    if a <= x0 + w and c >= x0 and b <= y0 + h and d >= y0]
        assert city_map.rows_in_box(x0, y0, x0 + w, y0 + h).tolist() == expected
    # Touching boxes count (closed intervals): a query ending exactly on a lane's x_min hits it.
    a = boxes[0]
    assert 0 in city_map.rows_in_box(a[0] - 5.0, a[1], a[0], a[3]).tolist()
