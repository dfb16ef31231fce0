"""The Argoverse 2 motion-forecasting dataset adapter (docs/format.md#argoverse-2).

A root holds, per split, either the released folder layout
`<root>/<split>/<scenario_id>/{scenario_<scenario_id>.parquet, log_map_archive_<scenario_id>.json}`
or the released archive `<root>/<split>.tar` (members `[./]<split>/<scenario_id>/<file>`, read
as a stream without extracting it; a gzip-compressed tar is accepted too). The folder wins when
both exist. Scenarios come in folder-name order (folder) or archive order (tar). Each scenario
is parsed with its own map; a folder without its scenario file or its map, or a scenario id seen
twice, is a per-scenario `DataError`.
"""

from __future__ import annotations

import tarfile
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from itertools import islice
from pathlib import Path
from typing import ClassVar

from ssl_lanes.errors import DataError

from ..constants import SPLITS
from ..types import Av2City, CityMap, ForecastingSequence, Split
from .map_json import parse_log_map
from .scenario import OBS_STEPS, PRED_STEPS, parse_scenario, scenario_seq_id

SPLIT_TARBALLS = {s: f"{s}.tar" for s in SPLITS}
#: Released split sizes (scenarios), for sanity checks on real data.
RELEASED_SPLIT_SIZES = {"train": 199_908, "val": 24_988, "test": 24_984}
DEFAULT_BATCH = 64


def scenario_file(scenario_id: str) -> str:
    return f"scenario_{scenario_id}.parquet"


def map_file(scenario_id: str) -> str:
    return f"log_map_archive_{scenario_id}.json"


@dataclass(frozen=True)
class RawScenario:
    """One scenario's files as read (bytes), before parsing; picklable for worker processes."""

    scenario_id: str  # the folder name
    source: str  # the folder, or `tarball:member folder`
    scenario: tuple[str, bytes] | None  # (source, bytes) of scenario_<id>.parquet
    log_map: tuple[str, bytes] | None  # (source, bytes) of log_map_archive_<id>.json
    problem: str | None = None  # e.g. a duplicate scenario id


def parse_raw(item: RawScenario, test: bool) -> ForecastingSequence:
    """The scenario with its map attached as `city_map` (raises `DataError`)."""
    if item.problem is not None:
        raise DataError(item.source, item.problem)
    if item.scenario is None:
        raise DataError(item.source, f"scenario folder without its "
                                     f"{scenario_file(item.scenario_id)}")
    if item.log_map is None:
        raise DataError(item.source, f"scenario folder without its map "
                                     f"{map_file(item.scenario_id)}")
    seq = parse_scenario(item.scenario[1], item.scenario[0], item.scenario_id, test)
    city_map = parse_log_map(item.log_map[1], item.log_map[0], Av2City(seq.city))
    return replace(seq, city_map=city_map)


def _read(path: Path) -> tuple[str, bytes] | None:
    if not path.is_file():
        return None
    try:
        return str(path), path.read_bytes()
    except OSError as e:
        raise DataError(path, f"cannot read: {e.strerror or e}") from e


def _folder_scenarios(folder: Path) -> list[Path]:
    try:
        return sorted((p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")),
                      key=lambda p: p.name)
    except OSError as e:
        raise DataError(folder, f"cannot list: {e.strerror or e}") from e


def _tar_split_member(name: str, split: str) -> tuple[str, str] | None:
    """(scenario folder, file name) of a member `[./][top/]<split>/<id>/<file>`, else None."""
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if len(parts) < 3 or parts[-3] != split or len(parts) > 4:
        return None
    return parts[-2], parts[-1]


def _tar_scenarios(tarball: Path, split: str, with_data: bool) -> Iterator[RawScenario]:
    """The archive's scenarios in archive order, one folder's members at a time (streamed)."""
    current: str | None = None
    files: dict[str, tuple[str, bytes]] = {}

    def flush() -> RawScenario:
        assert current is not None
        return RawScenario(current, f"{tarball}:{split}/{current}",
                           files.get(scenario_file(current)), files.get(map_file(current)))

    try:
        with tarfile.open(tarball, mode="r|*") as tar:
            while (member := tar.next()) is not None:
                tar.members.clear()
                where = _tar_split_member(member.name, split) if member.isfile() else None
                if where is None:
                    continue
                folder, name = where
                if folder != current:
                    if current is not None:
                        yield flush()
                    current, files = folder, {}
                if name in (scenario_file(folder), map_file(folder)):
                    data = b""
                    if with_data:
                        f = tar.extractfile(member)
                        data = f.read() if f is not None else b""
                    files[name] = (f"{tarball}:{member.name}", data)
            if current is not None:
                yield flush()
    except (tarfile.TarError, EOFError, zlib.error, OSError) as e:
        raise DataError(tarball, f"corrupt or truncated archive: {e}") from e


def _with_duplicates(items: Iterator[RawScenario]) -> Iterator[RawScenario]:
    """Each scenario, with a problem when its id (or its seq id) was already seen."""
    seen: dict[int, tuple[str, str]] = {}
    for item in items:
        key = scenario_seq_id(item.scenario_id)
        if key in seen:
            first_id, first = seen[key]
            problem = (f"duplicate scenario id {first_id} (also {first})"
                       if first_id == item.scenario_id
                       else f"seq id {key} of {item.scenario_id} collides with {first}")
            item = replace(item, problem=problem)
        else:
            seen[key] = (item.scenario_id, item.source)
        yield item


@dataclass(frozen=True)
class Argoverse2Dataset:
    """An Argoverse 2 motion-forecasting root (module docstring); the `DatasetAdapter` of AV2."""

    root: Path
    format = "argoverse2"
    obs_steps = OBS_STEPS
    future_steps = PRED_STEPS
    scene_attrs: ClassVar[tuple[str, ...]] = ("scenario_id",)
    track_attrs: ClassVar[tuple[str, ...]] = ("object_classes", "categories")

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def split_source(self, split: Split | str) -> Path | None:
        """The split's folder or archive, or None when the root has neither."""
        name = Split(split).value
        folder = self.root / name
        if folder.is_dir():
            return folder
        tarball = self.root / SPLIT_TARBALLS[name]
        return tarball if tarball.is_file() else None

    def splits(self) -> list[Split]:
        return [Split(s) for s in SPLITS if self.split_source(s) is not None]

    def _require(self, split: Split | str) -> Path:
        source = self.split_source(split)
        if source is None:
            name = Split(split).value
            raise DataError(self.root, f"no {name} split: neither {name}/ nor "
                                       f"{SPLIT_TARBALLS[name]} exists")
        return source

    def count(self, split: Split | str) -> int | None:
        """Scenario folders of a folder split (None for an archive: unknown without a pass)."""
        source = self._require(split)
        return len(_folder_scenarios(source)) if source.is_dir() else None

    def iter_raw(self, split: Split | str) -> Iterator[RawScenario]:
        """Every scenario of the split, files read but not parsed (module docstring order)."""
        source = self._require(split)
        if source.is_dir():
            items: Iterator[RawScenario] = (
                RawScenario(p.name, str(p), _read(p / scenario_file(p.name)),
                            _read(p / map_file(p.name)))
                for p in _folder_scenarios(source))
        else:
            items = _tar_scenarios(source, Split(split).value, True)
        return _with_duplicates(items)

    def parse_batch(self, items: Sequence[RawScenario], split: Split | str
                    ) -> list[ForecastingSequence | DataError]:
        """Per item, its scenario (with `city_map`) or its `DataError`."""
        test = Split(split) == Split.TEST
        out: list[ForecastingSequence | DataError] = []
        for item in items:
            try:
                out.append(parse_raw(item, test))
            except DataError as e:
                out.append(e)
        return out

    def iter_results(self, split: Split | str, batch_size: int = DEFAULT_BATCH
                     ) -> Iterator[list[ForecastingSequence | DataError]]:
        raw = self.iter_raw(split)
        while batch := list(islice(raw, batch_size)):
            yield self.parse_batch(batch, split)

    def scene_map(self, seq: ForecastingSequence) -> CityMap:
        """The scenario's own map (parsed with it)."""
        if seq.city_map is None:
            raise DataError(seq.source, "scenario parsed without its map")
        return seq.city_map
