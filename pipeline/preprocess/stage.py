"""The `preprocess` stage: one split of a dataset root → Parquet shards + a report.

The dataset adapter (pipeline/datasets.py: Argoverse v1 CSVs or Argoverse 2 scenario files) lists
the split's raw items and parses them; the stage does not know which one it has. The parent
process streams raw CSV bytes (folder in id order, tarball in archive order), cuts
them into shards of `shard_size` sequences and hands each shard to a worker process, with at
most two shards per worker in flight so memory stays bounded whatever the split size. Workers
parse maps once each (cached), parse `row_group_size` CSVs per pyarrow call, and stream row
groups into their shard file. The split folder is built under a temporary name and swapped in
at the end (`ssl_lanes.files.atomic_folder`): the path holds the complete old or the complete new
split at every instant, a killed run leaves no partial output, a re-run writes identical bytes,
and a second run into the same output exits with one line naming the first. The report's
per-scene phases (parse, compute, write) leave out each worker's one-time costs, reported apart:
city-map loading (`map_parse_seconds`) and library start-up (`startup_seconds`). Scenes of one
map are computed together (`record.preprocess_scenes`).
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import islice
from multiprocessing.pool import AsyncResult
from pathlib import Path

import pyarrow as pa
from tqdm import tqdm

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_folder
from ssl_lanes.params import PreprocessParams

from ..datasets import DatasetAdapter, open_dataset
from ..shards import ShardLayout, ShardWriter
from ..types import CityMap, ForecastingSequence, Split
from .config import PreprocessConfig
from .lane_graph import MapQuery
from .record import preprocess_scenes, records_table
from .scene import scene_frame

REPORT_FILE = "report.json"
PHASES = ("parse", "compute", "write")


def preprocess_config(p: PreprocessParams, dataset: DatasetAdapter | None = None
                      ) -> PreprocessConfig:
    """The per-scene settings of `p`, with the dataset's horizons (Argoverse v1's without one)."""
    horizons = {} if dataset is None else {"obs_steps": dataset.obs_steps,
                                           "future_steps": dataset.future_steps}
    return PreprocessConfig(pred_range=p.pred_range, cross_dist=p.cross_dist,
                            cross_angle=math.radians(p.cross_angle_deg), **horizons)


def shard_layout(dataset: DatasetAdapter) -> ShardLayout:
    """What the dataset's shards hold: its horizons and optional columns."""
    return ShardLayout(obs_steps=dataset.obs_steps, future_steps=dataset.future_steps,
                       scene_attrs=dataset.scene_attrs, actor_attrs=dataset.track_attrs)


@dataclass
class ShardResult:
    index: int
    scenes: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (source, reason)
    seconds: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    map_seconds: float = 0.0  # loading the shard's city maps: a parse on a process's first use
    startup_seconds: float = 0.0  # one-time library loading (`_startup`)


@dataclass(frozen=True)
class _Job:
    root: str
    split: str
    out: str
    params: PreprocessParams
    data_format: str = "argoverse1"  # resolved (never auto)


def _startup() -> float:
    """Seconds of one-time library loading that would otherwise land in the first row group's
    parse: pyarrow imports pandas (if installed) on its first `to_numpy` (~0.25 s here)."""
    t = time.perf_counter()
    pa.array([0.0]).to_numpy()
    return time.perf_counter() - t


def _process_shard(job: _Job, index: int, files: list) -> ShardResult:
    dataset = open_dataset(Path(job.root), job.data_format)
    cfg = preprocess_config(job.params, dataset)
    layout = shard_layout(dataset)
    with_future = job.split != Split.TEST.value
    res = ShardResult(index, startup_seconds=_startup())
    city_maps: dict[object, MapQuery] = {}

    def scene_map(seq: ForecastingSequence) -> CityMap | MapQuery:
        # A map error (MapError) is the city's, not this sequence's: it fails the stage even
        # under on_error: skip, so the map is loaded outside the skip handler.
        if seq.city_map is not None:  # the scene's own map (Argoverse 2), parsed with it
            return dataset.scene_map(seq)
        if seq.city not in city_maps:  # a city's map: parsed on a process's first use
            t = time.perf_counter()
            city_maps[seq.city] = MapQuery.of(dataset.scene_map(seq))
            res.map_seconds += time.perf_counter() - t
        return city_maps[seq.city]

    writer = ShardWriter(Path(job.out) / f"part-{index:05d}.parquet", layout=layout)
    try:
        for lo in range(0, len(files), job.params.row_group_size):
            t0 = time.perf_counter()
            parsed = dataset.parse_batch(files[lo:lo + job.params.row_group_size], job.split)
            t1, map_s = time.perf_counter(), res.map_seconds
            good, frames, maps = [], [], []
            for item in parsed:  # errors in file order, as a scene-by-scene loop meets them
                m = None if isinstance(item, DataError) else scene_map(item)
                try:
                    if isinstance(item, DataError):
                        raise item
                    frames.append(scene_frame(item, cfg))
                except DataError as err:
                    if job.params.on_error == "fail":
                        raise
                    res.skipped.append((err.path, err.problem))
                    continue
                good.append(item)
                maps.append(m)
            records = preprocess_scenes(good, maps, cfg, with_future, frames)
            track_ids = [[seq.track_ids[t] for t in rec.actors.track_idcs.tolist()]
                         for seq, rec in zip(good, records, strict=True)]
            t2 = time.perf_counter()
            if records:
                writer.write(records_table(records, track_ids, layout))
            res.scenes += len(records)
            t3 = time.perf_counter()
            compute = t2 - t1 - (res.map_seconds - map_s)
            for phase, dt in zip(PHASES, (t1 - t0, compute, t3 - t2), strict=True):
                res.seconds[phase] += dt
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return res


_JOB: _Job | None = None


def _init_worker(job: _Job) -> None:
    global _JOB
    _JOB = job


def _run_in_worker(task: tuple[int, list]) -> ShardResult:
    assert _JOB is not None
    return _process_shard(_JOB, *task)


def _shards(raw: Iterator, size: int) -> Iterator[tuple[int, list]]:
    index = 0
    while chunk := list(islice(raw, size)):
        yield index, chunk
        index += 1


@dataclass(frozen=True)
class SplitReport:
    split: str
    scenes: int
    shards: int
    skipped: list[tuple[str, str]]
    seconds: float
    phase_seconds: dict[str, float]
    shard_bytes: int
    #: One-time costs, apart from the per-scene phases (they would swamp a small split's ms per
    #: scene): each worker parses a city's map once (~1 s for a dense city), and loads libraries.
    map_parse_seconds: float = 0.0
    startup_seconds: float = 0.0

    def deterministic(self) -> dict:
        """The part of the report that goes into the (byte-identical) output folder."""
        return {"split": self.split, "scenes": self.scenes, "shards": self.shards,
                "skipped": [{"source": Path(s).name, "reason": r} for s, r in self.skipped]}

    def metrics(self) -> dict:
        n = max(self.scenes, 1)
        return {"scenes": self.scenes, "skipped": len(self.skipped), "seconds": self.seconds,
                "scenes_per_s": round(self.scenes / max(self.seconds, 1e-9), 1),
                "map_parse_seconds": self.map_parse_seconds,
                "startup_seconds": self.startup_seconds,
                "bytes_per_scene": round(self.shard_bytes / n, 1),
                "ms_per_scene_by_phase": {k: round(1e3 * v / n, 3)
                                          for k, v in self.phase_seconds.items()}}


def preprocess_split(root: str | Path, split: str, params: PreprocessParams,
                     workers: int | None = None, progress: bool = True,
                     data_format: str = "auto") -> SplitReport:
    """Preprocess one split of `root` (read by the `data_format` adapter: auto | argoverse1 |
    argoverse2) into `params.out/<split>/` (replacing it)."""
    split = Split(split).value
    dataset = open_dataset(Path(root), data_format)
    if dataset.split_source(split) is None:
        what = "CSV folder" if dataset.format == "argoverse1" else "scenario folder"
        raise DataError(root, f"no {split} split (neither its {what} nor its tarball)")
    out = Path(params.out) / split
    workers = workers or params.workers or os.cpu_count() or 1
    with atomic_folder(out) as tmp:  # one writer; the path holds the old or the new split
        report = _preprocess_into(tmp, dataset, split, params, workers, progress)
    return report


def _preprocess_into(tmp: Path, dataset: DatasetAdapter, split: str, params: PreprocessParams,
                     workers: int, progress: bool) -> SplitReport:
    """Write the shards and report.json of `split` into the (empty) folder `tmp`."""
    job = _Job(str(dataset.root), split, str(tmp), params, dataset.format)
    start = time.perf_counter()
    results: list[ShardResult] = []
    bar = tqdm(desc=f"preprocess {split}", unit="scene", disable=not progress, smoothing=0.05)
    tasks = _shards(dataset.iter_raw(split), params.shard_size)
    try:
        if workers == 1:
            for index, files in tasks:
                results.append(_process_shard(job, index, files))
                bar.update(results[-1].scenes + len(results[-1].skipped))
        else:  # at most two shards per worker in flight: bounded memory on any split size
            with mp.get_context("spawn").Pool(workers, _init_worker, (job,)) as pool:
                pending: deque[AsyncResult] = deque()
                for task in tasks:
                    pending.append(pool.apply_async(_run_in_worker, (task,)))
                    while pending and (len(pending) >= 2 * workers or pending[0].ready()):
                        results.append(pending.popleft().get())
                        bar.update(results[-1].scenes + len(results[-1].skipped))
                while pending:
                    results.append(pending.popleft().get())
                    bar.update(results[-1].scenes + len(results[-1].skipped))
    finally:
        bar.close()
    results.sort(key=lambda r: r.index)
    phase = {p: round(sum(r.seconds[p] for r in results), 3) for p in PHASES}
    report = SplitReport(
        split=split, scenes=sum(r.scenes for r in results), shards=len(results),
        skipped=[s for r in results for s in r.skipped],
        seconds=round(time.perf_counter() - start, 3), phase_seconds=phase,
        shard_bytes=sum(p.stat().st_size for p in tmp.glob("part-*.parquet")),
        map_parse_seconds=round(sum(r.map_seconds for r in results), 3),
        startup_seconds=round(sum(r.startup_seconds for r in results), 3),
    )
    (tmp / REPORT_FILE).write_text(json.dumps(report.deterministic(), indent=2) + "\n")
    return report
