"""The maneuver model (docs/labels.md#maneuvers): endpoint groups, constrained k-means per group,
nearest-centre assignment within the group, and the centres file that reloads it.

Longitudinal: `KMeansConstrained`, 3 clusters of (almost) equal size (size_min / size_max = floor /
ceil of n/3 ∓ `size_tolerance`), named decelerate < maintain_speed < accelerate by the centres' x;
lateral: 2 clusters (equal-size too when `lateral_equal_size`), the centre with the larger y is
turn_left (+y is the AGENT's left). Fitted on a seeded random sample when a group is larger than
`sample_size`. Assignment is the nearest centre within the group, not `KMeansConstrained.predict`
(which would re-impose the size limits on each split).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ssl_lanes.errors import DataError
from ssl_lanes.params import ManeuverLabelsParams

from ..types import Maneuver
from .labels import (
    FORMAT_VERSION,
    GROUP_LATERAL,
    GROUP_LONGITUDINAL,
    GROUP_NAMES,
    LATERAL,
    LONGITUDINAL,
    NONE,
)

CENTRES_FILE = "centres.json"


def endpoint_groups(endpoints: np.ndarray, lateral_angle_deg: float,
                    stationary_radius: float = 0.0) -> np.ndarray:
    """(n,) int8 group of each endpoint: 0 longitudinal, 1 lateral, -1 where the endpoint is NaN."""
    e = np.asarray(endpoints, dtype=np.float64).reshape(-1, 2)
    angle = np.degrees(np.abs(np.arctan2(e[:, 1], e[:, 0])))
    lateral = angle > lateral_angle_deg
    if stationary_radius > 0:
        lateral &= np.hypot(e[:, 0], e[:, 1]) >= stationary_radius
    groups = np.where(lateral, GROUP_LATERAL, GROUP_LONGITUDINAL).astype(np.int8)
    groups[~np.isfinite(e).all(axis=1)] = NONE
    return groups


def _nearest(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)
    return np.argmin(d2, axis=1)


@dataclass(frozen=True)
class ManeuverModel:
    """Fitted centres (in name order) and the group rule; `report` is the deterministic fit report.

    `longitudinal[i]` is the centre of `LONGITUDINAL[i]` (decelerate, maintain_speed, accelerate),
    `lateral[i]` that of `LATERAL[i]` (turn_left, turn_right).
    """

    longitudinal: np.ndarray  # (3, 2) float64
    lateral: np.ndarray  # (2, 2) float64
    lateral_angle_deg: float = 20.0
    stationary_radius: float = 0.0
    report: dict = field(default_factory=dict)
    fit_seconds: float = 0.0

    def groups(self, endpoints: np.ndarray) -> np.ndarray:
        return endpoint_groups(endpoints, self.lateral_angle_deg, self.stationary_radius)

    def assign(self, endpoints: np.ndarray, lane_change: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """(maneuver, group) int8 per endpoint: nearest centre within the group; -1 for NaN rows.

        `lane_change` (bool per endpoint) turns a longitudinal label into LANE_CHANGE.
        """
        e = np.asarray(endpoints, dtype=np.float64).reshape(-1, 2)
        groups = self.groups(e)
        labels = np.full(len(e), NONE, dtype=np.int8)
        for g, centres, names in ((GROUP_LONGITUDINAL, self.longitudinal, LONGITUDINAL),
                                  (GROUP_LATERAL, self.lateral, LATERAL)):
            rows = np.flatnonzero(groups == g)
            if rows.size:
                codes = np.array([int(m) for m in names], dtype=np.int8)
                labels[rows] = codes[_nearest(e[rows], centres)]
        if lane_change is not None:
            lc = np.asarray(lane_change, dtype=bool) & (groups == GROUP_LONGITUDINAL)
            labels[lc] = int(Maneuver.LANE_CHANGE)
        return labels, groups

    def centres_json(self) -> dict:
        def group(centres: np.ndarray, names: Sequence[Maneuver]) -> dict:
            return {"names": [m.name.lower() for m in names], "codes": [int(m) for m in names],
                    "centres": [[float(x), float(y)] for x, y in centres]}

        return {"version": FORMAT_VERSION, "lateral_angle_deg": float(self.lateral_angle_deg),
                "stationary_radius": float(self.stationary_radius),
                "longitudinal": group(self.longitudinal, LONGITUDINAL),
                "lateral": group(self.lateral, LATERAL)}

    @classmethod
    def from_centres_json(cls, data: Mapping) -> ManeuverModel:
        return cls(longitudinal=np.array(data["longitudinal"]["centres"], dtype=np.float64),
                   lateral=np.array(data["lateral"]["centres"], dtype=np.float64),
                   lateral_angle_deg=float(data["lateral_angle_deg"]),
                   stationary_radius=float(data.get("stationary_radius", 0.0)))


def load_model(out_dir: str | Path) -> ManeuverModel:
    """The model saved in `out_dir/centres.json` by the stage."""
    path = Path(out_dir) / CENTRES_FILE
    try:
        return ManeuverModel.from_centres_json(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(path, f"not a maneuver centres file ({exc})") from None


def size_limits(n: int, k: int, tolerance: float) -> tuple[int, int]:
    """(size_min, size_max) = floor((1 − tol) n/k), ceil((1 + tol) n/k), clipped to be feasible."""
    size_min = math.floor(n / k * (1.0 - tolerance) + 1e-9)
    size_max = math.ceil(n / k * (1.0 + tolerance) - 1e-9)
    return max(1, min(size_min, n // k)), max(size_max, -(-n // k))


def _fit_group(points: np.ndarray, k: int, equal_size: bool, params: ManeuverLabelsParams,
               group: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Fit one group; returns (centres, labels of the sample, report). Centres in fit order."""
    from k_means_constrained import KMeansConstrained

    n = len(points)
    rng = np.random.default_rng(np.random.SeedSequence(params.seed, spawn_key=(group,)))
    sample = (np.sort(rng.choice(n, params.sample_size, replace=False))
              if n > params.sample_size else np.arange(n))
    x = points[sample]
    size_min, size_max = size_limits(len(x), k, params.size_tolerance) if equal_size else (None,
                                                                                          None)
    km = KMeansConstrained(n_clusters=k, size_min=size_min, size_max=size_max,
                           n_init=params.n_init, max_iter=params.max_iter,
                           random_state=params.seed, n_jobs=1)
    km.fit(x)
    report = {"endpoints": int(n), "sample_size": int(len(x)), "size_min": size_min,
              "size_max": size_max, "inertia": round(float(km.inertia_), 6)}
    return np.asarray(km.cluster_centers_, dtype=np.float64), np.asarray(km.labels_), report


def fit_endpoints(endpoints: np.ndarray, params: ManeuverLabelsParams,
                  where: str | Path = "train") -> ManeuverModel:
    """Fit the model on train endpoints (n, 2) (rows with NaN are ignored)."""
    start = time.perf_counter()
    e = np.asarray(endpoints, dtype=np.float64).reshape(-1, 2)
    e = e[np.isfinite(e).all(axis=1)]
    groups = endpoint_groups(e, params.lateral_angle_deg, params.stationary_radius)
    report: dict = {"version": FORMAT_VERSION, "seed": params.seed,
                    "lateral_angle_deg": params.lateral_angle_deg,
                    "stationary_radius": params.stationary_radius,
                    "size_tolerance": params.size_tolerance, "n_init": params.n_init,
                    "max_iter": params.max_iter, "max_sample_size": params.sample_size,
                    "train_endpoints": int(len(e)), "groups": {}}
    centres: dict[str, np.ndarray] = {}
    for g, names, equal in ((GROUP_LONGITUDINAL, LONGITUDINAL, True),
                            (GROUP_LATERAL, LATERAL, params.lateral_equal_size)):
        gname, k = GROUP_NAMES[g], len(names)
        pts = e[groups == g]
        if len(pts) < k:
            raise DataError(where, f"only {len(pts)} {gname} AGENT endpoints with a full future "
                                   f"(|angle| {'≤' if g == 0 else '>'} "
                                   f"{params.lateral_angle_deg}°); need at least {k} to fit")
        c, labels, rep = _fit_group(pts, k, equal, params, g)
        # name order: ascending x (longitudinal) / descending y (lateral, +y = left)
        order = np.argsort(c[:, 0], kind="stable") if g == GROUP_LONGITUDINAL else \
            np.argsort(-c[:, 1], kind="stable")
        centres[gname] = c[order]
        sizes = np.bincount(labels, minlength=k)[order]
        rep["cluster_sizes"] = {m.name.lower(): int(s) for m, s in zip(names, sizes, strict=True)}
        rep["centres"] = {m.name.lower(): [float(v) for v in c[o]]
                          for m, o in zip(names, order, strict=True)}
        if g == GROUP_LATERAL:
            rep["opposite_y_signs"] = bool(centres[gname][0, 1] > 0 > centres[gname][1, 1])
        report["groups"][gname] = rep
    return ManeuverModel(longitudinal=centres["longitudinal"], lateral=centres["lateral"],
                         lateral_angle_deg=params.lateral_angle_deg,
                         stationary_radius=params.stationary_radius, report=report,
                         fit_seconds=round(time.perf_counter() - start, 3))
