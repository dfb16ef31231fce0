"""Dataset adapters: what the stages need from a dataset, whichever one it is.

Preprocessing and validation talk to a `DatasetAdapter` only: list a split's raw items, parse a
batch of them into `ForecastingSequence`s (or per-item `DataError`s), and give each scene's map.
The adapter also says the dataset's horizons and the optional shard columns it fills, so the
shards carry them (`pipeline.shards.ShardLayout`). Two adapters exist: Argoverse v1
(`argoverse1`, pipeline/argoverse/) and Argoverse 2 (`argoverse2`, pipeline/argoverse2/);
`open_dataset` picks one by name or, with `auto`, by the root's layout (docs/format.md).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol

from ssl_lanes.errors import ConfigError

from .argoverse.dataset import ArgoverseDataset
from .argoverse2.dataset import SPLIT_TARBALLS as AV2_TARBALLS
from .argoverse2.dataset import Argoverse2Dataset, scenario_file
from .constants import MAP_DIR, SPLIT_DIRS, SPLIT_TARBALLS, SPLITS
from .types import CityMap, ForecastingSequence, Split

FORMATS = ("auto", "argoverse1", "argoverse2")


class DatasetAdapter(Protocol):
    """The operations the stages use (both adapters implement them)."""

    root: Path
    format: str  # argoverse1 | argoverse2
    obs_steps: int  # observed steps (the scene's "now" is obs_steps - 1)
    future_steps: int
    scene_attrs: tuple[str, ...]  # extra scalar shard columns (ShardLayout.scene_attrs)
    track_attrs: tuple[str, ...]  # extra per-actor shard columns (ShardLayout.actor_attrs)

    def split_source(self, split: Split | str) -> Path | None: ...

    def splits(self) -> list[Split]: ...

    def count(self, split: Split | str) -> int | None: ...

    def iter_raw(self, split: Split | str) -> Iterator[Any]: ...

    def parse_batch(self, items: Sequence[Any], split: Split | str
                    ) -> list[ForecastingSequence | Exception]: ...

    def iter_results(self, split: Split | str, batch_size: int = ...
                     ) -> Iterator[list[ForecastingSequence | Exception]]: ...

    def scene_map(self, seq: ForecastingSequence) -> CityMap: ...


def _is_v1(root: Path) -> bool:
    return ((root / MAP_DIR).is_dir()
            or any((root / SPLIT_DIRS[s]).is_dir() or (root / SPLIT_TARBALLS[s]).is_file()
                   for s in SPLITS))


def _is_av2(root: Path) -> bool:
    for s in SPLITS:
        if (root / AV2_TARBALLS[s]).is_file():
            return True
        folder = root / s
        if folder.is_dir() and not (root / SPLIT_DIRS[s]).is_dir():
            try:
                sub = next((p for p in sorted(folder.iterdir()) if p.is_dir()), None)
            except OSError:
                continue
            if sub is not None and (sub / scenario_file(sub.name)).exists():
                return True
    return False


def detect_format(root: str | Path) -> str:
    """`argoverse1` or `argoverse2` by the root's layout; a root with neither layout counts as
    Argoverse v1 (whose reader then names what is missing); one with both is a ConfigError."""
    root = Path(root)
    v1, av2 = _is_v1(root), _is_av2(root)
    if v1 and av2:
        raise ConfigError(f"{root}: holds both Argoverse v1 and Argoverse 2 files; set "
                          "data.format to argoverse1 or argoverse2")
    return "argoverse2" if av2 else "argoverse1"


def open_dataset(root: str | Path, data_format: str = "auto") -> DatasetAdapter:
    """The adapter of `root` for `data_format` (auto | argoverse1 | argoverse2)."""
    if data_format not in FORMATS:
        raise ConfigError(f"data.format must be one of {', '.join(FORMATS)}, got {data_format!r}")
    if data_format == "auto":
        data_format = detect_format(root)
    if data_format == "argoverse2":
        return Argoverse2Dataset(Path(root))
    return ArgoverseDataset(Path(root))
