"""The named synthetic-dataset profiles: one `SynthProfile` each, the only table of them.

A profile fixes everything `ssl-lanes synth --profile NAME` varies by name: the size and lane
density of both cities (`roads.RoadProfile`), the traffic (`traffic.TrafficProfile`), the default
split sizes and the city mix. The names are `ssl_lanes.params.SynthProfileName`.
"""

from __future__ import annotations

from dataclasses import dataclass

from ssl_lanes.params import SynthProfileName

from .roads import RoadProfile
from .traffic import TrafficProfile


@dataclass(frozen=True)
class SynthProfile:
    """One named profile: map and traffic knobs, default sequence counts, city mix."""

    roads: RoadProfile
    traffic: TrafficProfile
    train: int  # default sequence counts per split (`--train/--val/--test` override them)
    val: int
    test: int
    mia_fraction: float = 0.5  # probability that a sequence is drawn in MIA (else PIT)


#: One profile per `SynthProfileName` (tests/test_synth_maps.py checks the keys).
PROFILES: dict[SynthProfileName, SynthProfile] = {
    # tests: a small city, few actors
    "tiny": SynthProfile(roads=RoadProfile(extent_m=400.0, density=0.6),
                         traffic=TrafficProfile(min_others=5, max_others=8),
                         train=40, val=20, test=10),
    # the DVC pipeline's dataset: moderate density
    "default": SynthProfile(roads=RoadProfile(extent_m=1500.0, density=0.35),
                            traffic=TrafficProfile(min_others=5, max_others=16),
                            train=4000, val=800, test=400),
    # benchmarks: Argoverse density (≈ 1,000-1,500 lane nodes within ±100 m, ≈ 15 actors)
    "dense": SynthProfile(roads=RoadProfile(extent_m=2000.0, density=1.0),
                          traffic=TrafficProfile(min_others=5, max_others=40),
                          train=2000, val=500, test=200),
}
