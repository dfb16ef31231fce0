"""Pretext tasks: one small module each, plugged into the one model (`attach_pretext`)."""

from __future__ import annotations

import numpy as np

from ssl_lanes.errors import ConfigError
from ssl_lanes.params import ModelConfig, Params

from .base import PretextTask, attach_pretext
from .d2i import DistanceToIntersection
from .maneuver import ManeuverClassification
from .masking import LaneMasking
from .success import SuccessClassification

TASKS: dict[str, type[PretextTask]] = {
    LaneMasking.name: LaneMasking,
    DistanceToIntersection.name: DistanceToIntersection,
    ManeuverClassification.name: ManeuverClassification,
    SuccessClassification.name: SuccessClassification,
}


def build_pretext(name: str, params: Params, model_config: ModelConfig,
                  class_counts: np.ndarray | None = None) -> PretextTask | None:
    """The task `name` configured from `params` ("none" → None); `class_counts` (per maneuver
    class, train split) is needed by maneuver with inverse-frequency class weights."""
    if name == "none":
        return None
    if name not in TASKS:
        raise ConfigError(f"pretext must be none or one of {', '.join(TASKS)}, got {name!r}")
    return TASKS[name].from_params(params, model_config, class_counts)


__all__ = ["TASKS", "PretextTask", "attach_pretext", "build_pretext", "DistanceToIntersection",
           "LaneMasking", "ManeuverClassification", "SuccessClassification"]
