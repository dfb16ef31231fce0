"""Argoverse v1 map files (docs/format.md#argoverse-v1-input-files): vector-map XML, lane table.

The XML is read with expat callbacks (no element tree is built, ~2x faster than
`ElementTree.parse` alone), in the layout argoverse-api's `load_lane_segments_from_xml` reads, but
stricter (unknown elements or tags, duplicate node ids, a repeated single tag are errors) and
reporting every problem as a `MapError` (a `DataError`) with the file, the line and the offending
lane/node: a map problem is the city's, never one sequence's (`on_error: skip` does not skip it).
Writers produce deterministic bytes and replace their target atomically. Rasters are never read.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import lru_cache
from math import isfinite
from pathlib import Path
from xml.parsers import expat

import numpy as np

from ssl_lanes.errors import MapError
from ssl_lanes.files import atomic_write

from ..constants import MAX_ABS_COORD, halluc_bbox_name, tableidx_name, vector_map_name
from ..types import City, CityMap, LaneSegment, TurnDirection

_SINGLE_TAGS = ("has_traffic_control", "turn_direction", "is_intersection",
                "l_neighbor_id", "r_neighbor_id")
_LIST_TAGS = ("predecessor", "successor")
_BOOLS = {"True": True, "False": False}
_TURNS = {t.name: t for t in TurnDirection}


# ---------------------------------------------------------------------------------------------
# Vector-map XML


def vector_map_bytes(segments: Sequence[LaneSegment]) -> bytes:
    """The XML text of `segments`, in the released layout.

    Points are written with `repr` (shortest exact float text, like the released files); equal
    points are one node, numbered 0, 1, ... in order of first use. All nodes precede all ways.
    """
    node_of: dict[tuple[float, float], int] = {}
    node_lines: list[str] = []
    way_lines: list[str] = []
    for s in segments:
        refs = []
        for x, y in np.asarray(s.centerline, dtype=np.float64)[:, :2].tolist():
            key = (x + 0.0, y + 0.0)  # -0.0 and 0.0 are one node
            ref = node_of.get(key)
            if ref is None:
                ref = node_of[key] = len(node_of)
                node_lines.append(f'\t<node id="{ref}" x="{key[0]!r}" y="{key[1]!r}" />\n')
            refs.append(ref)
        l_id = "None" if s.l_neighbor_id is None else int(s.l_neighbor_id)
        r_id = "None" if s.r_neighbor_id is None else int(s.r_neighbor_id)
        way_lines.append(
            f'\t<way lane_id="{int(s.id)}">\n'
            f'\t\t<tag k="has_traffic_control" v="{bool(s.has_traffic_control)}" />\n'
            f'\t\t<tag k="turn_direction" v="{TurnDirection(s.turn_direction).name}" />\n'
            f'\t\t<tag k="is_intersection" v="{bool(s.is_intersection)}" />\n'
            f'\t\t<tag k="l_neighbor_id" v="{l_id}" />\n'
            f'\t\t<tag k="r_neighbor_id" v="{r_id}" />\n'
            + "".join(f'\t\t<nd ref="{r}" />\n' for r in refs)
            + "".join(f'\t\t<tag k="predecessor" v="{int(p)}" />\n' for p in s.predecessors)
            + "".join(f'\t\t<tag k="successor" v="{int(q)}" />\n' for q in s.successors)
            + "\t</way>\n"
        )
    text = ("<ArgoverseVectorMap>\n" + "".join(node_lines) + "".join(way_lines)
            + "</ArgoverseVectorMap>\n")
    return text.encode("utf-8")


def write_vector_map(path: str | Path, segments: Sequence[LaneSegment]) -> None:
    """Write `segments` as a vector-map XML (deterministic bytes, atomic)."""
    data = vector_map_bytes(segments)
    atomic_write(path, lambda f: f.write(data))


_ID_RANGE = range(-(2**63), 2**63)  # ids are stored as int64


def _int(text: str | None) -> int | None:
    """`int(text)` (as argoverse-api reads ids), or None when `text` is not an integer that fits
    int64."""
    try:
        value = int(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return value if value in _ID_RANGE else None


def _float(text: str | None) -> float | None:
    """`float(text)` if finite, else None."""
    try:
        v = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if isfinite(v) else None


def _short(text: object, limit: int = 200) -> str:
    """`str(text)` cut to `limit` characters (some library messages quote a whole file header)."""
    text = str(text)
    return text if len(text) <= limit else text[:limit] + "..."


class _MapParser:
    """Expat handlers that build the lane segments of one vector-map XML."""

    def __init__(self, path: str, parser: expat.XMLParserType) -> None:
        self.path = path
        self.parser = parser
        self.depth = 0
        self.nodes: dict[int, tuple[float, float]] = {}
        self.segments: list[LaneSegment] = []
        self.seen: set[int] = set()
        self.lane: int | None = None
        self.lane_line = 0
        self.refs: list[int] = []
        self.tags: dict[str, str] = {}
        self.lists: dict[str, list[int]] = {}

    def fail(self, problem: str) -> None:
        raise MapError(self.path, f"line {self.parser.CurrentLineNumber}: {_short(problem, 500)}")

    def start(self, name: str, attrs: dict[str, str]) -> None:
        depth = self.depth
        self.depth += 1
        if depth == 0:
            if name != "ArgoverseVectorMap":
                self.fail(f"root element is <{name}>, expected <ArgoverseVectorMap>")
        elif depth == 1:
            if name == "node":
                self.node(attrs)
            elif name == "way":
                self.way(attrs)
            else:
                self.fail(f"unknown element <{name}> (expected <node> or <way>)")
        elif depth == 2 and self.lane is not None:
            if name == "nd":
                self.nd(attrs)
            elif name == "tag":
                self.tag(attrs)
            else:
                self.fail(f"lane {self.lane}: unknown element <{name}> (expected <nd> or <tag>)")
        else:
            self.fail(f"unexpected nested element <{name}>")

    def node(self, attrs: dict[str, str]) -> None:
        node_id, x, y = _int(attrs.get("id")), _float(attrs.get("x")), _float(attrs.get("y"))
        if node_id is None or x is None or y is None:
            self.fail(f"<node> needs an integer (int64) id and finite x, y; got {attrs}")
        if abs(x) > MAX_ABS_COORD or abs(y) > MAX_ABS_COORD:
            self.fail(f"node {node_id} at ({x!r}, {y!r}) is outside the plausible city extent "
                      f"(|x|, |y| <= {MAX_ABS_COORD:.0f} m)")
        if node_id in self.nodes:
            self.fail(f"duplicate node id {node_id}")
        self.nodes[node_id] = (x, y)

    def way(self, attrs: dict[str, str]) -> None:
        lane = _int(attrs.get("lane_id"))
        if lane is None:
            self.fail(f"<way> needs an integer lane_id (int64); got {attrs}")
        if lane in self.seen:
            self.fail(f"duplicate lane id {lane}")
        self.seen.add(lane)
        self.lane, self.lane_line = lane, self.parser.CurrentLineNumber
        self.refs, self.tags, self.lists = [], {}, {"predecessor": [], "successor": []}

    def nd(self, attrs: dict[str, str]) -> None:
        ref = _int(attrs.get("ref"))
        if ref is None:
            self.fail(f"lane {self.lane}: <nd> needs an integer ref (int64); got {attrs}")
        if ref not in self.nodes:
            self.fail(f"lane {self.lane} cites node {ref}, which is not defined before it")
        self.refs.append(ref)

    def tag(self, attrs: dict[str, str]) -> None:
        k, v = attrs.get("k"), attrs.get("v")
        if k is None or v is None:
            self.fail(f"lane {self.lane}: <tag> needs k and v; got {attrs}")
        if k in _LIST_TAGS:
            ref = _int(v)
            if ref is None:
                self.fail(f"lane {self.lane}: {k} {v!r} is not an integer lane id (int64)")
            self.lists[k].append(ref)
        elif k in _SINGLE_TAGS:
            if k in self.tags:
                self.fail(f"lane {self.lane}: tag {k} given twice")
            self.tags[k] = v
        else:
            self.fail(f"lane {self.lane}: unknown tag k={k!r}")

    def end(self, name: str) -> None:
        self.depth -= 1
        if self.depth == 1 and name == "way":
            self.finish_way()

    def finish_way(self) -> None:
        lane, tags = self.lane, self.tags

        def bad(problem: str) -> None:
            raise MapError(self.path, f"line {self.lane_line}: lane {lane}: {_short(problem, 500)}")

        missing = [k for k in _SINGLE_TAGS if k not in tags]
        if missing:
            bad(f"missing tag(s) {', '.join(missing)}")
        flags = {}
        for k in ("has_traffic_control", "is_intersection"):
            if tags[k] not in _BOOLS:
                bad(f"{k} is {tags[k]!r}, expected 'True' or 'False'")
            flags[k] = _BOOLS[tags[k]]
        turn = _TURNS.get(tags["turn_direction"])
        if turn is None:
            bad(f"turn_direction is {tags['turn_direction']!r}, expected LEFT, RIGHT or NONE")
        neighbours = {}
        for k in ("l_neighbor_id", "r_neighbor_id"):
            neighbours[k] = None if tags[k] == "None" else _int(tags[k])
            if tags[k] != "None" and neighbours[k] is None:
                bad(f"{k} is {tags[k]!r}, expected a lane id or 'None'")
        if len(self.refs) < 2:
            bad(f"centerline has {len(self.refs)} point(s), needs at least 2")
        nodes = self.nodes
        self.segments.append(LaneSegment(
            id=lane,
            centerline=np.array([nodes[r] for r in self.refs], dtype=np.float64),
            has_traffic_control=flags["has_traffic_control"],
            turn_direction=turn,
            is_intersection=flags["is_intersection"],
            l_neighbor_id=neighbours["l_neighbor_id"],
            r_neighbor_id=neighbours["r_neighbor_id"],
            predecessors=tuple(self.lists["predecessor"]),
            successors=tuple(self.lists["successor"]),
        ))
        self.lane = None


def read_vector_map(path: str | Path) -> list[LaneSegment]:
    """The lane segments of a vector-map XML, in file order (raises `MapError`)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MapError(path, f"cannot read vector map: {e.strerror or e}") from e
    parser = expat.ParserCreate()
    handlers = _MapParser(str(path), parser)
    parser.buffer_text = True
    parser.StartElementHandler = handlers.start
    parser.EndElementHandler = handlers.end
    try:
        parser.Parse(data, True)
    except expat.ExpatError as e:
        raise MapError(path, f"malformed XML at line {e.lineno}, column {e.offset}: "
                             f"{expat.ErrorString(e.code)}") from e
    return handlers.segments


# ---------------------------------------------------------------------------------------------
# Lane table: tableidx JSON + halluc bbox npy


def write_table_index(path: str | Path, lane_ids: Sequence[int] | np.ndarray) -> None:
    """Write the `{CITY}_{ID}_tableidx_to_laneid_map.json` object {"0": id0, "1": id1, ...}."""
    obj = {str(r): int(i) for r, i in enumerate(np.asarray(lane_ids).tolist())}
    data = json.dumps(obj).encode("utf-8")
    atomic_write(path, lambda f: f.write(data))


def read_table_index(path: str | Path) -> np.ndarray:
    """Lane id of each table row, (L,) int64, from a tableidx JSON (raises `MapError`)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_bytes())
    except OSError as e:
        raise MapError(path, f"cannot read table index: {e.strerror or e}") from e
    except ValueError as e:
        raise MapError(path, f"invalid JSON: {_short(e)}") from e
    except RecursionError as e:  # `[[[[...]]]]`: the decoder recurses once per level
        raise MapError(path, "invalid JSON: nested too deeply") from e
    if not isinstance(obj, dict):
        raise MapError(path, f"expected a JSON object, got {type(obj).__name__}")
    ids = np.zeros(len(obj), dtype=np.int64)  # keys are distinct, so L in-range keys fill it
    for key, value in obj.items():
        row = _int(key)
        if row is None or not 0 <= row < len(obj) or str(row) != key:
            raise MapError(path, f"key {key!r} is not a row index 0..{len(obj) - 1}")
        if isinstance(value, bool) or not isinstance(value, int) or value not in _ID_RANGE:
            raise MapError(path, f"row {key}: lane id {_short(repr(value))} is not an integer "
                                 "(int64)")
        ids[row] = value
    dup = _first_duplicate(ids)
    if dup is not None:
        raise MapError(path, f"lane id {dup} appears in more than one row")
    return ids


def write_bbox_table(path: str | Path, bbox: np.ndarray) -> None:
    """Write the `{CITY}_{ID}_halluc_bbox_table.npy` (L, 4) float64 table (np.save format)."""
    table = np.ascontiguousarray(bbox, dtype=np.float64).reshape(-1, 4)
    atomic_write(path, lambda f: np.save(f, table, allow_pickle=False))


def read_bbox_table(path: str | Path) -> np.ndarray:
    """The (L, 4) float64 [x_min, y_min, x_max, y_max] table of a bbox npy (raises `MapError`)."""
    path = Path(path)
    try:
        table = np.load(path, allow_pickle=False)
    except OSError as e:
        raise MapError(path, f"cannot read bbox table: {e.strerror or e}") from e
    except (ValueError, RecursionError) as e:
        raise MapError(path, f"not a numeric .npy array: {_short(e)}") from e
    if table.ndim != 2 or table.shape[1] != 4:
        raise MapError(path, f"shape {table.shape}, expected (L, 4)")
    if not np.issubdtype(table.dtype, np.floating):
        raise MapError(path, f"dtype {table.dtype}, expected float")
    table = table.astype(np.float64)
    bad = (~np.isfinite(table).all(axis=1) | (table[:, 0] > table[:, 2])
           | (table[:, 1] > table[:, 3]))
    if bad.any():
        raise MapError(path, f"row {int(np.flatnonzero(bad)[0])} is not a finite "
                             f"[x_min, y_min, x_max, y_max] box: {table[bad][0].tolist()}")
    far = (np.abs(table) > MAX_ABS_COORD).any(axis=1)
    if far.any():
        raise MapError(path, f"row {int(np.flatnonzero(far)[0])} {table[far][0].tolist()} is "
                             f"outside the plausible city extent (|x|, |y| <= "
                             f"{MAX_ABS_COORD:.0f} m)")
    return table


def _first_duplicate(ids: np.ndarray) -> int | None:
    s = np.sort(ids)
    dup = np.flatnonzero(s[1:] == s[:-1])
    return int(s[dup[0]]) if dup.size else None


# ---------------------------------------------------------------------------------------------
# City maps


def map_paths(map_dir: str | Path, city: City) -> tuple[Path, Path, Path]:
    """(xml, tableidx json, bbox npy) paths of `city` in `map_dir`."""
    d = Path(map_dir)
    c = City(city).value
    return d / vector_map_name(c), d / tableidx_name(c), d / halluc_bbox_name(c)


def build_city_map(map_dir: str | Path, city: City) -> CityMap:
    """Read and cross-check a city's map files (uncached; see `load_city_map`).

    Without the JSON/npy pair the table is built from the XML (row order = XML way order, bboxes
    hallucinated with `types.halluc_bbox`). With them, rows follow the JSON and must cover
    exactly the XML's lane ids. One of the pair without the other is an error.
    """
    city = City(city)
    xml, js, npy = map_paths(map_dir, city)
    if not xml.is_file():
        raise MapError(xml, "vector map is missing")
    segments = read_vector_map(xml)
    if not js.exists() and not npy.exists():
        return CityMap.from_segments(city, segments, source=str(xml))
    for p in (js, npy):
        if not p.exists():
            raise MapError(p, "missing (the table JSON and bbox npy come as a pair)")
    return city_map_from_table(city, xml, segments, js, read_table_index(js),
                               npy, read_bbox_table(npy))


def city_map_from_table(city: City, xml: Path, segments: Sequence[LaneSegment], js: Path,
                        ids: np.ndarray, npy: Path, table: np.ndarray) -> CityMap:
    """The map of `segments` in the row order of a read table pair, after cross-checks."""
    if len(table) != len(ids):
        raise MapError(npy, f"{len(table)} rows but {js.name} has {len(ids)}")
    by_id = {s.id: s for s in segments}
    unknown = [int(i) for i in ids if int(i) not in by_id]
    if unknown:
        raise MapError(js, f"{len(unknown)} lane id(s) not in {xml.name}, e.g. {unknown[0]}")
    if len(ids) != len(segments):
        listed = set(ids.tolist())
        absent = [s.id for s in segments if s.id not in listed]
        raise MapError(js, f"{len(absent)} lane id(s) of {xml.name} have no row, "
                           f"e.g. {absent[0]}")
    ordered = tuple(by_id[int(i)] for i in ids)
    return CityMap(city=City(city), segments=ordered, halluc_bbox=table, source=str(xml))


def _stamp(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_mtime_ns, st.st_size


@lru_cache(maxsize=4)
def _cached_city_map(map_dir: str, city: City, stamps: tuple) -> CityMap:
    return build_city_map(map_dir, city)


def load_city_map(map_dir: str | Path, city: City) -> CityMap:
    """`build_city_map`, cached per process on the resolved folder and the files' mtime/size.

    The returned map is shared between callers: treat it as read-only.
    """
    city = City(city)
    resolved = Path(map_dir).resolve()
    stamps = tuple(_stamp(p) for p in map_paths(resolved, city))
    return _cached_city_map(str(resolved), city, stamps)


def clear_map_cache() -> None:
    """Forget every map `load_city_map` has cached."""
    _cached_city_map.cache_clear()


def write_map_files(map_dir: str | Path, city_map: CityMap) -> None:
    """Write the XML, table JSON and bbox npy of `city_map` (XML way order = table order)."""
    xml, js, npy = map_paths(map_dir, city_map.city)
    xml.parent.mkdir(parents=True, exist_ok=True)
    write_vector_map(xml, city_map.segments)
    write_table_index(js, city_map.lane_ids)
    write_bbox_table(npy, city_map.halluc_bbox)
