"""The Argoverse v1 dataset adapter: one object that finds splits and maps under a root.

Preprocessing talks to this adapter only, and gets the common records of `pipeline.types`
(`ForecastingSequence`, `CityMap`), so another dataset needs only another adapter.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from ..constants import MAP_DIR, SPLITS
from ..types import City, CityMap, ForecastingSequence, Split
from . import forecasting
from .forecasting import DEFAULT_BATCH, SequenceRef
from .map_files import load_city_map


@dataclass(frozen=True)
class ArgoverseDataset:
    """An Argoverse v1 root: `map_files/` plus, per split, a CSV folder or the official tarball.

    A split folder (`train/data`, `val/data`, `test_obs/data`) wins over its tarball when both
    are present. Maps are parsed once per process (`load_city_map` caches them).
    """

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def map_dir(self) -> Path:
        return self.root / MAP_DIR

    def split_source(self, split: Split | str) -> Path | None:
        """The split's CSV folder or tarball, or None when the root has neither."""
        return forecasting.split_source(self.root, split)

    def splits(self) -> list[Split]:
        """The splits present under the root, in train, val, test order."""
        return [Split(s) for s in SPLITS if self.split_source(s) is not None]

    def sequences(self, split: Split | str) -> list[SequenceRef]:
        """The split's sequences, sorted numerically by id (raises `DataError` on a file stem that
        is not an integer or a sequence id two files share, e.g. `1.csv` and `001.csv`)."""
        return forecasting.list_sequences(self.root, split)

    def iter_sequences(self, split: Split | str) -> Iterator[ForecastingSequence]:
        """Every parsed sequence of the split (folder: id order; tarball: archive order; raises
        `DataError` at the first bad file or duplicate id)."""
        return forecasting.iter_split(self.root, split)

    def iter_batches(self, split: Split | str, batch_size: int = DEFAULT_BATCH
                     ) -> Iterator[list[ForecastingSequence]]:
        """The split's sequences in lists of up to `batch_size`, one pyarrow parse per list."""
        return forecasting.iter_split_batches(self.root, split, batch_size)

    def city_map(self, city: City | str) -> CityMap:
        """The city's map (cached per process; treat as read-only; raises `MapError`)."""
        return load_city_map(self.map_dir, City(city))
