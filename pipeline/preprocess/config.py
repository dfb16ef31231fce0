"""The per-scene compute settings of preprocessing (docs/format.md), reference defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ssl_lanes.errors import ConfigError

from ..shards import NUM_SCALES


@dataclass(frozen=True)
class PreprocessConfig:
    """Per-scene preprocessing settings: a compute config derived from the `preprocess` params
    section (`stage.preprocess_config`: degrees → radians) and the dataset's horizons, not a params
    section itself. `num_scales` is the shard format's `NUM_SCALES` (other values only for tests
    of the lane-graph code: such records do not fit a shard).

    `pred_range` is (x_min, x_max, y_min, y_max) in the scene frame, closed intervals.
    `cross_dist` / `cross_angle`: node-level left/right edges need a centre distance strictly below
    `cross_dist` metres and a wrapped segment-heading difference strictly below `cross_angle` rad.
    """

    pred_range: tuple[float, float, float, float] = (-100.0, 100.0, -100.0, 100.0)
    num_scales: int = NUM_SCALES
    cross_dist: float = 6.0
    cross_angle: float = math.pi / 4
    #: The dataset's horizons (the adapter's): steps observed (the scene's "now" is step
    #: obs_steps - 1) and future steps stored. Argoverse v1: 20 / 30; Argoverse 2: 50 / 60.
    obs_steps: int = 20
    future_steps: int = 30

    def __post_init__(self) -> None:
        x_min, x_max, y_min, y_max = self.pred_range
        if not (x_min <= 0 <= x_max and y_min <= 0 <= y_max and x_min < x_max and y_min < y_max):
            raise ConfigError(f"pred_range {self.pred_range} must be (x_min, x_max, y_min, y_max) "
                              "around the AGENT: x_min < x_max, y_min < y_max, (0, 0) inside")
        if self.num_scales < 1:
            raise ConfigError(f"num_scales must be >= 1, got {self.num_scales}")
        if not self.cross_dist > 0:
            raise ConfigError(f"cross_dist must be > 0, got {self.cross_dist}")
        if self.obs_steps < 2 or self.future_steps < 1:
            raise ConfigError(f"obs_steps must be >= 2 and future_steps >= 1, got "
                              f"{self.obs_steps} / {self.future_steps}")
        if not 0 < self.cross_angle <= math.pi:
            raise ConfigError(f"cross_angle must be in (0, pi], got {self.cross_angle}")
