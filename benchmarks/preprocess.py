"""Preprocessing throughput on the `dense` synthetic profile (Argoverse density).

Prints scenes/s/core end to end (CSV parse + compute + Parquet write, one process) with the phase
breakdown, and shard bytes/scene. Targets (issue 3): >= 150 scenes/s/core, <= 30 KB/scene.

    python benchmarks/preprocess.py [--root DIR] [--scenes 2000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from ssl_lanes.params import PreprocessParams
from ssl_lanes.pipeline.argoverse.dataset import ArgoverseDataset
from ssl_lanes.pipeline.preprocess.stage import preprocess_split
from ssl_lanes.pipeline.synth.dataset import generate_dataset
from ssl_lanes.pipeline.types import City


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path(tempfile.gettempdir()) / "ssl-lanes-dense")
    ap.add_argument("--scenes", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if not (args.root / "train").exists():
        generate_dataset(args.root, profile="dense", seed=0,
                         counts={"train": args.scenes, "val": 1, "test": 1})
    ds = ArgoverseDataset(args.root)
    t0 = time.perf_counter()
    for city in City:
        ds.city_map(city)
    print(f"map parse (both cities, once per process): {time.perf_counter() - t0:.2f} s")
    out = Path(tempfile.mkdtemp(prefix="ssl-lanes-shards-"))
    try:
        for r in range(args.repeats):
            params = PreprocessParams(out=str(out))
            rep = preprocess_split(args.root, "train", params, workers=1, progress=False)
            m = rep.metrics()
            per_scene = sum(m["ms_per_scene_by_phase"].values())
            print(f"run {r + 1}: {rep.scenes} scenes, {m['scenes_per_s']:.0f} scenes/s/core "
                  f"(wall), {1e3 / per_scene:.0f} scenes/s/core (parse+compute+write), "
                  f"{m['bytes_per_scene'] / 1e3:.1f} KB/scene; ms/scene "
                  + ", ".join(f"{k} {v:.2f}" for k, v in m["ms_per_scene_by_phase"].items())
                  + f"; apart: map parse {m['map_parse_seconds']:.2f} s, "
                  f"start-up {m['startup_seconds']:.2f} s")
    finally:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
