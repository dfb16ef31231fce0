"""`ssl-lanes validate ROOT`: check every scene and map file of a dataset root.

The root is read through its dataset adapter (pipeline/datasets.py; `data.format`, auto by
layout). Argoverse 2 roots: every scenario folder of every present split is parsed with its map;
a problem is anything the readers reject (one line per scenario: an unreadable or truncated
Parquet or map JSON, missing columns, no focal track, a folder without its map, a duplicate
scenario id, a truncated archive). The rest of this docstring is about Argoverse v1 roots.

Problems (exit code 1) are anything the readers reject: a malformed CSV, XML, JSON or npy; a
table pair that disagrees with its XML; a truncated tarball; a duplicate sequence id; a missing
map for a city that sequences use; no split at all. Warnings do not fail the check: lane
references to lanes absent from the map (the released maps are pruned, so they have some and
the readers drop them), a bbox row that does not contain its lane's centerline, a map without
its table pair (rows are then built from the XML), a missing map no sequence uses, a lane listed
as its own successor or predecessor (kept as the file says: a self-loop edge of the lane graph).
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ssl_lanes.errors import DataError

from .argoverse import map_files as mf
from .constants import MAP_DIR, SPLITS
from .datasets import DatasetAdapter, open_dataset
from .types import City, CityMap

MAX_LISTED = 50


@dataclass
class ValidationReport:
    """What `validate_root` found; `problems` and `warnings` are (file, message) pairs."""

    root: str
    data_format: str = "argoverse1"
    sequences: dict[str, int] = field(default_factory=dict)  # valid sequences per present split
    cities: dict[str, dict[str, int]] = field(default_factory=dict)  # split -> city -> count
    lanes: dict[str, int] = field(default_factory=dict)  # city -> lanes of its valid map
    problems: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[tuple[str, str]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    def problem(self, err: DataError) -> None:
        self.problems.append((err.path, err.problem))

    def format(self, max_listed: int = MAX_LISTED) -> str:
        """A human summary: counts per split and city, then warnings and problems (capped)."""
        lines = [f"validate {self.root} ({self.data_format})"]
        for split in SPLITS:
            if split in self.sequences:
                by_city = ", ".join(f"{c} {n}" for c, n in sorted(self.cities[split].items()))
                lines.append(f"  {split}: {self.sequences[split]} valid sequences"
                             + (f" ({by_city})" if by_city else ""))
            else:
                lines.append(f"  {split}: not present")
        if self.data_format == "argoverse1":
            maps = ", ".join(f"{c} {n} lanes" for c, n in sorted(self.lanes.items()))
            lines.append(f"  maps: {maps or 'none readable'}")
        else:
            lines.append("  maps: one per scenario, read with it")
        for title, items in (("warnings", self.warnings), ("problems", self.problems)):
            if items:
                lines.append(f"  {title} ({len(items)}):")
                lines += [f"    {path}: {msg}" for path, msg in items[:max_listed]]
                if len(items) > max_listed:
                    lines.append(f"    ... and {len(items) - max_listed} more")
        lines.append("OK" if self.ok else f"FAILED: {len(self.problems)} problem(s)")
        return "\n".join(lines)


def _check_split(dataset: DatasetAdapter, split: str, report: ValidationReport) -> None:
    if dataset.split_source(split) is None:
        return
    cities: Counter[str] = Counter()
    valid = 0
    try:
        total = dataset.count(split)
        with tqdm(total=total, desc=f"{split} scenes", unit="scene", disable=None,
                  file=sys.stderr) as bar:
            for results in dataset.iter_results(split):
                for r in results:
                    if isinstance(r, DataError):  # duplicate ids too: the readers' own rule
                        report.problem(r)
                    else:
                        cities[r.city.value] += 1
                        valid += 1
                bar.update(len(results))
    except DataError as e:  # the tarball itself is broken: stop this split
        report.problem(e)
    report.sequences[split] = valid
    report.cities[split] = dict(cities)


def _self_references(city_map: CityMap, max_listed: int = 5) -> str | None:
    """One line listing the lanes that are their own successor or predecessor, or None."""
    loops = []
    for s in city_map.segments:
        kinds = [k for k, refs in (("successor", s.successors), ("predecessor", s.predecessors))
                 if s.id in refs]
        if kinds:
            loops.append(f"lane {s.id} ({' and '.join(kinds)})")
    if not loops:
        return None
    more = f", ... and {len(loops) - max_listed} more" if len(loops) > max_listed else ""
    return (f"{len(loops)} lane(s) list themselves as their own successor or predecessor: "
            + ", ".join(loops[:max_listed]) + more)


def _map_warnings(city_map: CityMap, xml: Path, report: ValidationReport) -> None:
    loops = _self_references(city_map)
    if loops:
        report.warnings.append((str(xml), loops))
    known = city_map.row_of
    dangling = sum(
        sum(i not in known for i in (*s.predecessors, *s.successors))
        + sum(i is not None and i not in known for i in (s.l_neighbor_id, s.r_neighbor_id))
        for s in city_map.segments)
    if dangling:
        report.warnings.append((str(xml), f"{dangling} predecessor/successor/neighbour "
                                          "reference(s) to lanes not in the map (ignored)"))
    pts, off = city_map.centerline_points, city_map.centerline_offsets
    if len(pts):
        lo = np.minimum.reduceat(pts, off[:-1])
        hi = np.maximum.reduceat(pts, off[:-1])
        box = city_map.halluc_bbox
        outside = np.flatnonzero((lo < box[:, :2]).any(axis=1) | (hi > box[:, 2:]).any(axis=1))
        if outside.size:
            report.warnings.append((
                str(mf.map_paths(xml.parent, city_map.city)[2]),
                f"{outside.size} bbox row(s) do not contain their lane's centerline, e.g. row "
                f"{int(outside[0])} (lane {int(city_map.lane_ids[outside[0]])})"))


def _check_map(map_dir: Path, city: City, used: bool, report: ValidationReport) -> None:
    xml, js, npy = mf.map_paths(map_dir, city)
    if not xml.is_file():
        item = (str(xml), "vector map is missing"
                + ("" if used else " (no sequence uses this city)"))
        (report.problems if used else report.warnings).append(item)
        return
    segments = ids = table = None
    try:
        segments = mf.read_vector_map(xml)
    except DataError as e:
        report.problem(e)
    present = [p.exists() for p in (js, npy)]
    if present == [False, False]:
        report.warnings.append((str(xml), "no table JSON/npy beside it; rows follow the XML"))
    for path, reader in ((js, mf.read_table_index), (npy, mf.read_bbox_table)):
        if not path.exists():
            if any(present):
                report.problems.append((str(path), "missing (the table JSON and bbox npy come "
                                                   "as a pair)"))
            continue
        try:
            value = reader(path)
        except DataError as e:
            report.problem(e)
            continue
        if path == js:
            ids = value
        else:
            table = value
    if segments is None or (any(present) and (ids is None or table is None)):
        return
    try:
        city_map = (CityMap.from_segments(city, segments, source=str(xml)) if ids is None
                    else mf.city_map_from_table(city, xml, segments, js, ids, npy, table))
    except DataError as e:
        report.problem(e)
        return
    report.lanes[city.value] = city_map.num_lanes
    _map_warnings(city_map, xml, report)


def validate_root(root: str | Path, data_format: str = "auto") -> ValidationReport:
    """Check every scene of every present split under `root`, and (Argoverse v1) both cities'
    map files; `data_format`: auto | argoverse1 | argoverse2."""
    root = Path(root)
    report = ValidationReport(root=str(root))
    if not root.is_dir():
        report.problems.append((str(root), "dataset root is not a folder"))
        return report
    dataset = open_dataset(root, data_format)
    report.data_format = dataset.format
    for split in SPLITS:
        _check_split(dataset, split, report)
    if not report.sequences:
        expected = ("train/data/ or forecasting_train_v1.1.tar.gz" if dataset.format ==
                    "argoverse1" else "train/<scenario_id>/ or train.tar")
        report.problems.append((str(root), f"no forecasting split found (expected e.g. "
                                           f"{expected})"))
    if dataset.format == "argoverse1":  # city maps shared by every scene (AV2: per scenario)
        used = {c for by_city in report.cities.values() for c in by_city}
        for city in City:
            _check_map(root / MAP_DIR, city, city.value in used, report)
    return report


def main_validate(root: str, data_format: str = "auto") -> int:
    """Validate `root`, print the summary, and return the exit code (0 clean, 1 problems)."""
    report = validate_root(root, data_format)
    print(report.format())
    return report.exit_code
