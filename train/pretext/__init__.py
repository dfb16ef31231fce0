"""Pretext tasks: one small module each, plugged into the one model (`attach_pretext`)."""

from __future__ import annotations

import numpy as np

from ssl_lanes.errors import ConfigError
from ssl_lanes.params import ModelConfig, Params

from .base import PretextTask, attach_pretext
from .combined import CombinedPretext, UncertaintyWeighting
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


def build_pretext(name: str | tuple[str, ...], params: Params, model_config: ModelConfig,
                  class_counts: np.ndarray | None = None) -> PretextTask | None:
    """The task `name` configured from `params` ("none" or () → None; several names → one
    `CombinedPretext`); `class_counts` (per maneuver class, train split) is needed by maneuver
    with inverse-frequency class weights."""
    names = (() if name == "none" else (name,)) if isinstance(name, str) else tuple(name)
    unknown = [n for n in names if n not in TASKS]
    if unknown:
        raise ConfigError(f"pretext must be none or among {', '.join(TASKS)}, got {unknown[0]!r}")
    tasks = [TASKS[n].from_params(params, model_config, class_counts) for n in names]
    if not tasks:
        return None
    return tasks[0] if len(tasks) == 1 else CombinedPretext(tasks)


__all__ = ["TASKS", "CombinedPretext", "PretextTask", "UncertaintyWeighting", "attach_pretext",
           "build_pretext", "DistanceToIntersection", "LaneMasking", "ManeuverClassification",
           "SuccessClassification"]
