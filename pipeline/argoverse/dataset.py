"""The Argoverse v1 dataset adapter: one object that finds splits and maps under a root.

Preprocessing talks to this adapter only, and gets the common records of `pipeline.types`
(`ForecastingSequence`, `CityMap`), so another dataset needs only another adapter.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from ssl_lanes.errors import DataError

from ..constants import MAP_DIR, OBS_STEPS, PRED_STEPS, SPLIT_STEPS, SPLITS
from ..types import City, CityMap, ForecastingSequence, Split
from . import forecasting
from .forecasting import DEFAULT_BATCH, SequenceRef, parse_forecasting_batch
from .map_files import load_city_map


@dataclass(frozen=True)
class ArgoverseDataset:
    """An Argoverse v1 root: `map_files/` plus, per split, a CSV folder or the official tarball.

    A split folder (`train/data`, `val/data`, `test_obs/data`) wins over its tarball when both
    are present. Maps are parsed once per process (`load_city_map` caches them).
    """

    root: Path
    # the DatasetAdapter attributes (pipeline/datasets.py)
    format = "argoverse1"
    obs_steps = OBS_STEPS
    future_steps = PRED_STEPS
    scene_attrs: ClassVar[tuple[str, ...]] = ()
    track_attrs: ClassVar[tuple[str, ...]] = ()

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

    # -- the DatasetAdapter operations (pipeline/datasets.py) ---------------------------------

    def count(self, split: Split | str) -> int | None:
        """Valid and invalid CSV names of a folder split (None for a tarball)."""
        source = self.split_source(split)
        if source is None or not source.is_dir():
            return None
        return sum(map(len, forecasting.scan_split(self.root, split)))

    def iter_raw(self, split: Split | str) -> Iterator[tuple[str, bytes]]:
        """(source, bytes) of every CSV of the split (`forecasting.iter_raw`)."""
        return forecasting.iter_raw(self.root, split)

    def parse_batch(self, items: Sequence[tuple[str, bytes]], split: Split | str
                    ) -> list[ForecastingSequence | DataError]:
        return parse_forecasting_batch(items, SPLIT_STEPS[Split(split).value])

    def iter_results(self, split: Split | str, batch_size: int = DEFAULT_BATCH
                     ) -> Iterator[list[ForecastingSequence | DataError]]:
        return forecasting.iter_split_results(self.root, split, batch_size)

    def scene_map(self, seq: ForecastingSequence) -> CityMap:
        """The map of the sequence's city (raises `MapError`, which fails a whole split)."""
        return self.city_map(City(seq.city))
