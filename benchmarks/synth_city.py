"""Synthetic city generation time per profile and city (the map stage of `ssl-lanes synth`).

    python benchmarks/synth_city.py [--repeats 3]

Prints, per profile and city, the median wall time of `generate_city` over `--repeats` runs
(seed 0), the lane-segment count and the intersection-segment count. Generation runs once per
city per `ssl-lanes synth`, so seconds here add to every synth run directly.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from ssl_lanes.pipeline.synth.profiles import PROFILES
from ssl_lanes.pipeline.synth.roads import generate_city
from ssl_lanes.pipeline.types import City


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'profile':8} {'city':4} {'median s':>9} {'segments':>9} {'intersection':>13}")
    for name, profile in PROFILES.items():
        for city in City:
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                segs = generate_city(city, profile.roads, np.random.default_rng(0))
                times.append(time.perf_counter() - t0)
            inter = sum(s.is_intersection for s in segs)
            print(f"{name:8} {city.value:4} {statistics.median(times):9.3f} {len(segs):9d} "
                  f"{inter:13d}")


if __name__ == "__main__":
    main()
