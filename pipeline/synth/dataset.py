"""Write a whole synthetic dataset root in the released Argoverse v1 or Argoverse 2 layout.

Argoverse v1 (`data_format="argoverse1"`, the default):
    ROOT/map_files/pruned_argoverse_{MIA_10316,PIT_10314}_vector_map.xml (+ tableidx JSON, bbox npy)
    ROOT/train/data/<id>.csv, ROOT/val/data/<id>.csv, ROOT/test_obs/data/<id>.csv
Argoverse 2 (`"argoverse2"`; the same two cities, 110-step scenes, `av2.py`):
    ROOT/{train,val,test}/<scenario_id>/scenario_<scenario_id>.parquet
    ROOT/{train,val,test}/<scenario_id>/log_map_archive_<scenario_id>.json
Both:
    ROOT/SYNTHETIC.json       generator version, seed, profile, counts, measured density
    ROOT/ground_truth.csv     per sequence: split, seq_id, city, the AGENT's true maneuver (AV2:
                              the shards' seq_id of the scenario, its city name, + scenario_id)

Every sequence draws from its own seed (root seed, split, index), so the bytes do not depend on
the number of worker processes. The root is built under a temporary name and swapped in at the end
(`ssl_lanes.files.atomic_folder`).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from ssl_lanes.files import atomic_folder
from ssl_lanes.params import SynthFormat, SynthProfileName

from ..argoverse.forecasting import write_forecasting_csv
from ..argoverse.map_files import write_map_files
from ..arrays import concat_ranges
from ..constants import MAP_DIR, OBS_STEPS, SPLIT_DIRS, SPLIT_STEPS, SPLITS
from ..types import City, CityMap, Maneuver
from .av2 import LOCAL_MAP_RADIUS, LocalMaps, write_scenario
from .av2 import SPLIT_STEPS as AV2_SPLIT_STEPS
from .profiles import PROFILES, SynthProfile
from .roads import generate_city
from .traffic import AV2_HORIZON, V1_HORIZON, TrafficGenerator

#: Bump when the generator's output changes for the same seed and profile.
GENERATOR_VERSION = "1.0"
METADATA_FILE = "SYNTHETIC.json"
GROUND_TRUTH_FILE = "ground_truth.csv"


@dataclass(frozen=True)
class SynthSummary:
    root: str
    profile: str
    seed: int
    counts: dict[str, int]
    lanes_per_city: dict[str, int]
    seconds: float
    mean_lane_nodes_100m: float
    mean_actors_step19_100m: float  # Argoverse 2: at step 49
    format: str = "argoverse1"


# Per-process state for worker processes (set once by _init_worker, read by _make_sequence).
_STATE: dict = {}


def _sequence_seed(seed: int, split_index: int, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence(seed, spawn_key=(split_index, index))


def _init_worker(generators: dict[City, TrafficGenerator], maps: dict[City, CityMap],
                 out: Path, mia_fraction: float, local: dict[City, LocalMaps] | None = None
                 ) -> None:
    _STATE.update(generators=generators, maps=maps, out=out, mia_fraction=mia_fraction,
                  local=local)


def _density(city_map: CityMap, step19: np.ndarray) -> tuple[int, int]:
    """Lane nodes and actors (observed at step 19) within ±100 m of the AGENT at step 19."""
    centre = step19[0]
    rows = city_map.rows_near(centre[0], centre[1], 100.0)
    nodes = 0
    if rows.size:
        starts = city_map.centerline_offsets[rows]
        lens = city_map.centerline_offsets[rows + 1] - starts
        pts = np.take(city_map.centerline_points, concat_ranges(starts, lens), axis=0)
        mids = (pts[1:] + pts[:-1]) / 2
        keep = np.ones(len(mids), dtype=bool)
        keep[np.cumsum(lens)[:-1] - 1] = False  # drop pairs that straddle two lanes
        inside = np.all(np.abs(mids[keep] - centre) <= 100.0, axis=1)
        nodes = int(inside.sum())
    actors = int(np.all(np.abs(step19 - centre) <= 100.0, axis=1).sum())
    return nodes, actors


class _Written(NamedTuple):
    """One written sequence: what ground_truth.csv and SYNTHETIC.json report of it."""

    split: str
    seq_id: int
    city: str
    maneuver: int
    lane_nodes: int  # lane nodes within ±100 m of the AGENT "now"
    actors: int  # actors within ±100 m of the AGENT "now"
    scenario_id: str | None = None  # Argoverse 2 only
    lanes: int = 0  # lanes of the scenario's local map (Argoverse 2 only)


def _make_sequence(job: tuple[int, int, int, int]) -> _Written:
    seed, split_index, index, seq_id = job
    rng = np.random.default_rng(_sequence_seed(seed, split_index, index))
    city = City.MIA if rng.random() < _STATE["mia_fraction"] else City.PIT
    split = SPLITS[split_index]
    if _STATE["local"] is not None:  # Argoverse 2
        scene = _STATE["generators"][city].scene(seq_id, AV2_SPLIT_STEPS[split], rng)
        w = write_scenario(_STATE["out"] / split, scene, _STATE["local"][city], rng)
        return _Written(split, w.seq_id, w.city, int(scene.maneuver), w.lane_nodes_100m,
                        w.actors_now_100m, w.scenario_id, w.lanes)
    scene = _STATE["generators"][city].scene(seq_id, SPLIT_STEPS[split], rng)
    seq = scene.sequence
    write_forecasting_csv(_STATE["out"] / SPLIT_DIRS[split] / f"{seq_id}.csv", seq)
    at19 = seq.row_step == OBS_STEPS - 1
    step19 = seq.xy[at19][np.argsort(seq.row_track[at19], kind="stable")]
    nodes, actors = _density(_STATE["maps"][city], step19)
    return _Written(split, seq_id, city.value, int(scene.maneuver), nodes, actors)


def _jobs(seed: int, counts: dict[str, int]) -> Iterator[tuple[int, int, int, int]]:
    next_id = 1
    for split_index, split in enumerate(SPLITS):
        for index in range(counts[split]):
            yield seed, split_index, index, next_id
            next_id += 1


def _generate_into(tmp: Path, out: Path, profile: str, seed: int, spec: SynthProfile,
                   n: dict[str, int], workers: int | None, start: float,
                   data_format: SynthFormat = "argoverse1") -> SynthSummary:
    av2 = data_format == "argoverse2"
    maps: dict[City, CityMap] = {}
    for i, city in enumerate(City):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(100 + i,)))
        maps[city] = CityMap.from_segments(city, generate_city(city, spec.roads, rng))
        if not av2:
            write_map_files(tmp / MAP_DIR, maps[city])
    horizon = AV2_HORIZON if av2 else V1_HORIZON
    generators = {c: TrafficGenerator(m, spec.traffic, horizon) for c, m in maps.items()}
    local = {c: LocalMaps(m) for c, m in maps.items()} if av2 else None

    jobs = list(_jobs(seed, n))
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs) // 50 + 1))
    init = (generators, maps, tmp, spec.mia_fraction, local)
    bar = tqdm(total=len(jobs), desc=f"synth {profile}", unit="seq", smoothing=0.1)
    rows: list[_Written] = []
    if workers == 1:
        _init_worker(*init)
        results: Iterator = map(_make_sequence, jobs)
    else:  # fork shares the generated maps with the workers without pickling them
        pool = mp.get_context("fork").Pool(workers, _init_worker, init)
        results = pool.imap(_make_sequence, jobs, chunksize=32)
    try:
        for row in results:
            rows.append(row)
            bar.update()
    finally:
        bar.close()
        if workers > 1:
            pool.terminate()

    lines = ["split,seq_id,city,maneuver" + (",scenario_id" if av2 else "")]
    lines += [f"{r.split},{r.seq_id},{r.city},{Maneuver(r.maneuver).name.lower()}"
              + (f",{r.scenario_id}" if av2 else "") for r in rows]
    (tmp / GROUND_TRUTH_FILE).write_text("\n".join(lines) + "\n")
    nodes = np.array([r.lane_nodes for r in rows], dtype=float)
    actors = np.array([r.actors for r in rows], dtype=float)
    summary = SynthSummary(
        root=str(out), profile=profile, seed=seed, counts=n,
        lanes_per_city={c.value: m.num_lanes for c, m in maps.items()},
        seconds=round(time.perf_counter() - start, 3),
        mean_lane_nodes_100m=round(float(nodes.mean()), 1) if rows else 0.0,
        mean_actors_step19_100m=round(float(actors.mean()), 1) if rows else 0.0,
        format=data_format,
    )
    meta = {
        "synthetic": True,
        "generator": "ssl-lanes synth",
        "generator_version": GENERATOR_VERSION,
        "profile": profile,
        "seed": seed,
        "counts": n,
        "lanes_per_city": summary.lanes_per_city,
        "mean_lane_nodes_within_100m": summary.mean_lane_nodes_100m,
        "mean_actors_at_step19_within_100m": summary.mean_actors_step19_100m,
        "maneuver_counts": {m.name.lower(): sum(r.maneuver == m for r in rows)
                            for m in Maneuver},
    }
    if av2:  # keys of Argoverse 2 roots only (v1 roots keep their bytes)
        lanes = np.array([r.lanes for r in rows], dtype=float)
        meta.update({
            "format": data_format,
            "steps": {"observed": horizon.obs_steps, "future": horizon.pred_steps},
            "local_map_radius_m": LOCAL_MAP_RADIUS,
            "mean_lanes_per_local_map": round(float(lanes.mean()), 1) if rows else 0.0,
        })
        meta["mean_actors_at_step49_within_100m"] = meta.pop("mean_actors_at_step19_within_100m")
    (tmp / METADATA_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return summary


def generate_dataset(out: str | Path, profile: SynthProfileName = "default", seed: int = 0,
                     counts: dict[str, int | None] | None = None,
                     workers: int | None = None,
                     data_format: SynthFormat = "argoverse1") -> SynthSummary:
    """Generate the dataset root `out` (replacing it) in the `data_format` layout and return what
    was written."""
    spec = PROFILES[profile]
    n = {s: getattr(spec, s) for s in SPLITS}
    n.update({k: v for k, v in (counts or {}).items() if v is not None})
    start = time.perf_counter()
    out = Path(out)
    with atomic_folder(out) as tmp:  # one writer; the path holds the old or the new root
        for split in SPLITS:
            (tmp / (split if data_format == "argoverse2" else SPLIT_DIRS[split])).mkdir(
                parents=True)
        summary = _generate_into(tmp, out, profile, seed, spec, n, workers, start, data_format)
    return summary
