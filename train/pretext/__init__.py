"""Pretext tasks: one small module each, plugged into the one model (`attach_pretext`)."""

from __future__ import annotations

import numpy as np

from ssl_lanes.params import ModelParams, Params, PretextTaskName

from .base import PretextTask, attach_pretext
from .combined import CombinedPretext, UncertaintyWeighting
from .d2i import DistanceToIntersection
from .maneuver import ManeuverClassification
from .masking import LaneMasking
from .success import SuccessClassification

#: The task of each name of `ssl_lanes.params.PretextTaskName` (the one list of pretext tasks;
#: tests/test_pretext.py checks that the keys are its names, in its order, and each class's `name`).
TASKS: dict[PretextTaskName, type[PretextTask]] = {
    "mask": LaneMasking,
    "d2i": DistanceToIntersection,
    "maneuver": ManeuverClassification,
    "success": SuccessClassification,
}


def build_pretext(name: str | tuple[str, ...], params: Params, model_config: ModelParams,
                  class_counts: np.ndarray | None = None) -> PretextTask | None:
    """The task `name` configured from `params` ("none" or () → None; several names → one
    `CombinedPretext`); `class_counts` (per maneuver class, train split) is needed by maneuver
    with inverse-frequency class weights. Names come checked from `Params.pretext`."""
    names = (() if name == "none" else (name,)) if isinstance(name, str) else tuple(name)
    tasks = [TASKS[n].from_params(params, model_config, class_counts) for n in names]
    if not tasks:
        return None
    return tasks[0] if len(tasks) == 1 else CombinedPretext(tasks)


__all__ = ["TASKS", "CombinedPretext", "PretextTask", "UncertaintyWeighting", "attach_pretext",
           "build_pretext", "DistanceToIntersection", "LaneMasking", "ManeuverClassification",
           "SuccessClassification"]
