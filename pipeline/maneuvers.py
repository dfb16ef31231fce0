"""The `maneuvers` stage: AGENT maneuver labels by constrained k-means (docs/labels.md#maneuvers).

Feature: the AGENT's scene-frame endpoint 3.0 s ahead (future step index 29), for scenes whose
AGENT future is fully valid. |atan2(y, x)| ≤ `lateral_angle_deg` → longitudinal group, else
lateral. Fitted on the **train split only**, on a seeded random sample when a group is larger than
`sample_size`:

- longitudinal: `KMeansConstrained`, 3 clusters of (almost) equal size (size_min / size_max =
  floor / ceil of n/3 ∓ `size_tolerance`), named decelerate < maintain_speed < accelerate by the
  centres' x (a centre is the mean endpoint of its cluster);
- lateral: 2 clusters (equal-size too when `lateral_equal_size`), the centre with the larger y is
  turn_left (+y is the AGENT's left), the other turn_right.

Every scene of every split is then labelled with the same centres: the nearest centre **within its
group** (not `KMeansConstrained.predict`, which would re-impose the size limits on each split).
Scenes without a full AGENT future (the test split) get -1.

Lane change (overrides a longitudinal label only), from the lane graph stored in the shard (no
map access): the lane nearest the start (origin, heading +x) and the lane nearest the end (heading
future[28] → future[29], or over the last `heading_baseline` metres when the AGENT is slow), each
among heading-aligned lanes (`heading_tolerance_deg`) by point-to-segment distance to the node
segments, are distinct — no end lane is a start lane or on a start lane's successor chain — both
distances are ≤ `lane_width`, neither lane has a turn node, and the end lane is a left/right
neighbour (recorded on either side) of the start lane or of a lane up to `successor_hops`
successors down its chain. Lanes within `tie_margin` of the nearest one count as nearest too:
lanes overlap where they fork or merge, and an AGENT on either branch followed its lane. The
`lane_change` output column holds the rule's result for every scene with a full future (lateral
scenes too, for inspection); `maneuver` is LANE_CHANGE only where the scene is also longitudinal.

Outputs (the folder is written as one unit: built under a temporary name, then swapped in;
same shards and params → identical bytes):
    OUT/centres.json        the fitted centres with their names and codes (reloadable model)
    OUT/fit_report.json     group sizes, sample sizes, seed, size limits, cluster sizes
    OUT/<split>.parquet     seq_id int64, maneuver int8, group int8, endpoint_x/y float32,
                            lane_change bool; sorted by seq_id
    OUT/endpoints.png       optional figure: train endpoints coloured by label, the centres
The returned metrics (timings, per-split counts, agreement with `ground_truth.csv` on synthetic
roots) are for `results/maneuvers.json`; they are the only place timings go.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_folder, atomic_write, atomic_write_json
from ssl_lanes.params import ManeuverParams

from .constants import SPLITS
from .shards import ShardRows, iter_shard, shard_paths
from .types import Maneuver

CENTRES_FILE = "centres.json"
FIT_REPORT_FILE = "fit_report.json"
FIGURE_FILE = "endpoints.png"
GROUND_TRUTH_FILE = "ground_truth.csv"
FORMAT_VERSION = "2"  # 2: the `truth` column

NONE = -1  # label / group of a scene without a full AGENT future
GROUP_LONGITUDINAL, GROUP_LATERAL = 0, 1
GROUP_NAMES = ("longitudinal", "lateral")
#: Cluster names of each group in centre order (ascending x; descending y).
LONGITUDINAL = (Maneuver.DECELERATE, Maneuver.MAINTAIN_SPEED, Maneuver.ACCELERATE)
LATERAL = (Maneuver.TURN_LEFT, Maneuver.TURN_RIGHT)
CLASS_NAMES = tuple(m.name.lower() for m in Maneuver)  # index = Maneuver code

#: Shard columns this stage reads (the lane graph only for files with labelled scenes).
FUTURE_COLUMNS = ("future", "future_valid")
COLUMNS = ("future", "future_valid", "lane_ids", "node_ctrs", "node_feats", "turn", "lane_idcs",
           "suc_pairs", "left_pairs", "right_pairs")

OUTPUT_SCHEMA = pa.schema(
    [pa.field("seq_id", pa.int64(), nullable=False),
     pa.field("maneuver", pa.int8(), nullable=False),
     pa.field("group", pa.int8(), nullable=False),
     pa.field("endpoint_x", pa.float32(), nullable=False),
     pa.field("endpoint_y", pa.float32(), nullable=False),
     pa.field("lane_change", pa.bool_(), nullable=False),
     # the generator's true maneuver where the root has ground_truth.csv (synthetic), else -1
     pa.field("truth", pa.int8(), nullable=False)],
    metadata={"ssl_lanes.maneuvers_version": FORMAT_VERSION},
)


# ---------------------------------------------------------------------------------------------
# the model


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


def _fit_group(points: np.ndarray, k: int, equal_size: bool, params: ManeuverParams,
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


def fit_endpoints(endpoints: np.ndarray, params: ManeuverParams,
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


# ---------------------------------------------------------------------------------------------
# lane change (per scene, vectorised over nodes)


def lane_distances(points: np.ndarray, headings: np.ndarray, node_ctrs: np.ndarray,
                   node_feats: np.ndarray, lane_idcs: np.ndarray, num_lanes: int,
                   heading_tolerance_deg: float) -> np.ndarray:
    """(P, L) distance from each point (P, 2) to each lane's centerline, counting only the lane's
    node segments [ctr − feat/2, ctr + feat/2] whose direction is within the tolerance of the
    point's heading vector (P, 2); inf where a lane has no such segment (or the heading is 0)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    h = np.asarray(headings, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(node_ctrs, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(node_feats, dtype=np.float64).reshape(-1, 2)
    out = np.full((len(p), num_lanes), np.inf)
    if len(c) == 0 or len(p) == 0:
        return out
    a = c - d / 2.0  # segment starts
    len2 = (d * d).sum(axis=1)  # (N,)
    rel = p[:, None, :] - a[None, :, :]  # (P, N, 2)
    t = np.clip((rel * d).sum(axis=-1) / np.maximum(len2, 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(rel - t[..., None] * d, axis=-1)  # (P, N)
    hn = np.linalg.norm(h, axis=1)
    cos = (h @ d.T) / np.maximum(hn[:, None] * np.sqrt(len2)[None, :], 1e-12)
    ok = (cos >= math.cos(math.radians(heading_tolerance_deg)) - 1e-12) \
        & (len2 > 1e-12)[None, :] & (hn > 1e-12)[:, None]
    dist = np.where(ok, dist, np.inf)
    rows = np.broadcast_to(np.arange(len(p))[:, None], dist.shape)
    cols = np.broadcast_to(np.asarray(lane_idcs, dtype=np.int64)[None, :], dist.shape)
    np.minimum.at(out, (rows.ravel(), cols.ravel()), dist.ravel())
    return out


def successor_reach(starts: np.ndarray, suc_pairs: np.ndarray, hops: int,
                    num_lanes: int | None = None) -> np.ndarray:
    """(L,) bool: lanes reachable from any of `starts` in 0..hops successor steps (pairs [i, j])."""
    starts = np.asarray(starts, dtype=np.int64).reshape(-1)
    suc_pairs = np.asarray(suc_pairs, dtype=np.int64).reshape(-1, 2)
    if num_lanes is None:
        num_lanes = int(max(starts.max(initial=-1), suc_pairs.max(initial=-1))) + 1
    reach = np.zeros(num_lanes, dtype=bool)
    reach[starts] = True
    frontier = reach.copy()
    for _ in range(hops):
        nxt = np.zeros(num_lanes, dtype=bool)
        nxt[suc_pairs[frontier[suc_pairs[:, 0]], 1]] = True
        frontier = nxt & ~reach
        if not frontier.any():
            break
        reach |= frontier
    return reach


def _pairs(scene: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    p = scene.get(name)
    return np.zeros((0, 2), dtype=np.int64) if p is None else np.asarray(p, np.int64).reshape(-1, 2)


def _num_lanes(scene: Mapping[str, np.ndarray]) -> int:
    n = len(scene["lane_ids"]) if scene.get("lane_ids") is not None else 0
    idcs = np.asarray(scene["lane_idcs"])
    n = max(n, int(idcs.max()) + 1 if idcs.size else 0)
    for name in ("suc_pairs", "left_pairs", "right_pairs"):
        p = _pairs(scene, name)
        n = max(n, int(p.max()) + 1 if p.size else 0)
    return n


def lane_change_rule(scene: Mapping[str, np.ndarray], end: np.ndarray, end_heading: np.ndarray,
                     params: ManeuverParams) -> bool:
    """Lane change (docs/labels.md#lane-change) of one scene (keys = shard column names: node_ctrs,
    node_feats, lane_idcs, turn, suc_pairs, left_pairs, right_pairs, optionally lane_ids).

    Start = origin with heading +x; end = `end` with heading `end_heading`. The "nearest lane" of
    a position is every heading-aligned lane within `tie_margin` of the nearest one (lanes overlap
    where a lane forks or merges; an AGENT on either branch followed its lane). Lane change iff
    the nearest distance of both positions is ≤ lane_width, no end lane is a start lane or on the
    successor chain (≤ successor_hops) of a start lane, and some non-turn end lane is a left/right
    neighbour of a non-turn start lane or of a lane on its successor chain.
    """
    ctrs = np.asarray(scene["node_ctrs"]).reshape(-1, 2)
    if len(ctrs) == 0:
        return False
    lane_idcs = np.asarray(scene["lane_idcs"]).astype(np.int64)
    num = _num_lanes(scene)
    points = np.array([[0.0, 0.0], np.asarray(end, dtype=np.float64)])
    headings = np.array([[1.0, 0.0], np.asarray(end_heading, dtype=np.float64)])
    dist = lane_distances(points, headings, ctrs, scene["node_feats"], lane_idcs, num,
                          params.heading_tolerance_deg)
    best = dist.min(axis=1)
    if not (best <= params.lane_width).all():
        return False
    near = dist <= (best + params.tie_margin)[:, None]
    starts, ends = near[0], near[1]
    suc = _pairs(scene, "suc_pairs")
    if (successor_reach(np.flatnonzero(starts), suc, params.successor_hops, num) & ends).any():
        return False  # the AGENT followed (one of) its lane(s)
    turn_lane = np.zeros(num, dtype=bool)
    turn_lane[lane_idcs[np.asarray(scene["turn"]).reshape(-1, 2).any(axis=1)]] = True
    starts, ends = starts & ~turn_lane, ends & ~turn_lane
    if not starts.any() or not ends.any():
        return False
    chain = successor_reach(np.flatnonzero(starts), suc, params.successor_hops, num)
    side = np.concatenate([_pairs(scene, "left_pairs"), _pairs(scene, "right_pairs")])
    # a side relation recorded by either lane counts: (end, chain) or (chain, end)
    hit = (ends[side[:, 0]] & chain[side[:, 1]]) | (ends[side[:, 1]] & chain[side[:, 0]])
    return bool(hit.any())


# ---------------------------------------------------------------------------------------------
# scanning shards


@dataclass(frozen=True)
class SplitScan:
    """Per scene of one split, in shard order: the AGENT endpoint (NaN without a full future)
    and the lane-change rule's result (False without a full future)."""

    split: str
    seq_id: np.ndarray  # (n,) int64
    endpoint: np.ndarray  # (n, 2) float64
    lane_change: np.ndarray  # (n,) bool

    def __len__(self) -> int:
        return int(self.seq_id.shape[0])


def agent_futures(rows: ShardRows, heading_baseline: float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per scene of a row group: the AGENT endpoint future[29] (B, 2), its end heading vector
    (B, 2), float64, NaN where the AGENT future is not fully valid, and that full-future mask.

    End heading = future[29] − q for the latest q of (origin, future[0..28]) at least
    `heading_baseline` metres from future[29] (0 → future[29] − future[28]; at walking speed one
    0.1 s step is mostly noise); the origin → end direction if none is that far, +x if the AGENT
    did not move at all.
    """
    b = len(rows)
    end = np.full((b, 2), np.nan)
    heading = np.full((b, 2), np.nan)
    full = np.zeros(b, dtype=bool)
    if "future" not in rows.values or "future_valid" not in rows.values:
        return end, heading, full
    off, voff = rows.offsets["future"], rows.offsets["future_valid"]
    has = (off[1:] > off[:-1]) & (voff[1:] > voff[:-1])  # null futures have no items
    idx = np.flatnonzero(has)
    fut = rows.values["future"][off[:-1][has]].astype(np.float64)  # AGENT = first actor
    full[idx] = rows.values["future_valid"][voff[:-1][has]].all(axis=1)
    last = fut[:, -1]
    prev = np.concatenate([np.zeros((len(fut), 1, 2)), fut[:, :-1]], axis=1)  # (b, 30, 2)
    far = np.linalg.norm(last[:, None, :] - prev, axis=-1) >= max(heading_baseline, 1e-9)
    far[:, 0] = True  # the origin is the fallback
    j = far.shape[1] - 1 - np.argmax(far[:, ::-1], axis=1)  # latest far-enough point
    vec = last - prev[np.arange(len(fut)), j]
    still = np.linalg.norm(vec, axis=1) <= 1e-9
    vec[still] = (1.0, 0.0)
    end[idx], heading[idx] = last, vec
    end[~full] = np.nan
    heading[~full] = np.nan
    return end, heading, full


def _split_folder(shards_dir: Path, split: str) -> list[Path]:
    folder = shards_dir / split
    if not folder.is_dir():
        raise DataError(folder, f"no {split} shards (run `ssl-lanes preprocess` first)")
    paths = shard_paths(folder)
    if not paths and not (folder / "report.json").exists():
        raise DataError(folder, "no part-*.parquet shard files and no preprocess report")
    return paths


def scan_split(folder: str | Path, params: ManeuverParams, split: str = "",
               progress: bool = False) -> SplitScan:
    """Endpoints and lane-change flags of every scene of one split folder."""
    folder = Path(folder)
    split = split or folder.name
    paths = _split_folder(folder.parent, folder.name)
    try:
        total = sum(pq.ParquetFile(p).metadata.num_rows for p in paths)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(folder, f"unreadable shard file ({exc})") from None
    seq_ids, ends, lcs = [], [], []
    with tqdm(total=total, desc=f"maneuvers {split}", unit="scene", disable=not progress,
              smoothing=0.05) as bar:
        for path in paths:
            # futures first: the lane graph is read only where some AGENT has a full future
            heads = [agent_futures(r, params.heading_baseline)
                     for r in iter_shard(path, FUTURE_COLUMNS)]
            graphs = (iter_shard(path, COLUMNS) if any(f.any() for _, _, f in heads)
                      else iter_shard(path, ()))
            for (end, heading, full), rows in zip(heads, graphs, strict=True):
                lc = np.zeros(len(rows), dtype=bool)
                for i in np.flatnonzero(full):
                    lc[i] = lane_change_rule(rows.scene(int(i)), end[i], heading[i], params)
                seq_ids.append(rows.seq_id.astype(np.int64))
                ends.append(end)
                lcs.append(lc)
                bar.update(len(rows))
    return SplitScan(
        split=split,
        seq_id=np.concatenate(seq_ids) if seq_ids else np.zeros(0, dtype=np.int64),
        endpoint=np.concatenate(ends) if ends else np.zeros((0, 2)),
        lane_change=np.concatenate(lcs) if lcs else np.zeros(0, dtype=bool),
    )


def fit_maneuvers(train_shard_dir: str | Path, params: ManeuverParams,
                  progress: bool = False) -> ManeuverModel:
    """Fit the model on the train split folder (`<shards>/train`)."""
    scan = scan_split(train_shard_dir, params, "train", progress)
    _check_train(scan, train_shard_dir)
    return fit_endpoints(scan.endpoint, params, train_shard_dir)


def _check_train(scan: SplitScan, where: str | Path) -> None:
    if not np.isfinite(scan.endpoint).all(axis=1).any():
        raise DataError(where, f"no usable train scene: none of {len(scan)} scenes has a fully "
                               "valid AGENT future")


# ---------------------------------------------------------------------------------------------
# outputs


def labels_table(scan: SplitScan, labels: np.ndarray, groups: np.ndarray,
                 truth: np.ndarray | None = None) -> pa.Table:
    """The split's output table, sorted by seq_id; `truth` (per scan row, -1 = unknown)."""
    order = np.argsort(scan.seq_id, kind="stable")
    e = scan.endpoint[order].astype(np.float32)
    truth = np.full(len(scan), NONE) if truth is None else truth
    return pa.Table.from_arrays(
        [pa.array(scan.seq_id[order], pa.int64()), pa.array(labels[order], pa.int8()),
         pa.array(groups[order], pa.int8()), pa.array(e[:, 0], pa.float32()),
         pa.array(e[:, 1], pa.float32()), pa.array(scan.lane_change[order], pa.bool_()),
         pa.array(truth[order], pa.int8())],
        schema=OUTPUT_SCHEMA)


def _write_parquet(path: Path, table: pa.Table) -> None:
    atomic_write(path, lambda f: pq.write_table(
        table, f, compression="zstd", compression_level=3, use_dictionary=False,
        write_statistics=False, row_group_size=max(1, table.num_rows)))


def read_labels(out_dir: str | Path, split: str) -> pa.Table:
    """One split's labels table as written by the stage (sorted by seq_id)."""
    path = Path(out_dir) / f"{split}.parquet"
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(path, f"not a readable maneuver label file ({exc})") from None
    if table.schema.remove_metadata() != OUTPUT_SCHEMA.remove_metadata():
        raise DataError(path, "unexpected columns: re-run `ssl-lanes maneuvers`")
    return table


def read_ground_truth(path: str | Path) -> dict[str, dict[int, int]]:
    """`ground_truth.csv` of a synthetic root → split → seq_id → Maneuver code."""
    path = Path(path)
    codes = {name: i for i, name in enumerate(CLASS_NAMES)}
    out: dict[str, dict[int, int]] = {}
    try:
        with path.open(newline="") as f:
            for line, row in enumerate(csv.DictReader(f), start=2):
                try:
                    out.setdefault(row["split"], {})[int(row["seq_id"])] = codes[row["maneuver"]]
                except (KeyError, ValueError, TypeError):
                    raise DataError(path, f"line {line}: expected split,seq_id,city,maneuver "
                                          f"with a known maneuver, got {row}") from None
    except OSError as exc:
        raise DataError(path, f"cannot read ({exc})") from None
    return out


def agreement(true: np.ndarray, pred: np.ndarray) -> dict:
    """Accuracy, 6 × 6 confusion (rows true, columns predicted, Maneuver code order), recall and
    precision per class, and the majority-class baseline, over rows where both are labelled."""
    k = len(CLASS_NAMES)
    true, pred = np.asarray(true), np.asarray(pred)
    ok = (true >= 0) & (pred >= 0)
    t, p = true[ok].astype(np.int64), pred[ok].astype(np.int64)
    cm = np.bincount(t * k + p, minlength=k * k).reshape(k, k)
    n = int(cm.sum())
    rows, cols = cm.sum(axis=1), cm.sum(axis=0)

    def ratio(a: int, b: int) -> float | None:
        return round(a / b, 4) if b else None

    return {
        "scenes": n,
        "accuracy": ratio(int(np.trace(cm)), n),
        "majority_baseline": ratio(int(rows.max()) if n else 0, n),
        "classes": list(CLASS_NAMES),
        "confusion": cm.tolist(),
        "recall": {c: ratio(int(cm[i, i]), int(rows[i])) for i, c in enumerate(CLASS_NAMES)},
        "precision": {c: ratio(int(cm[i, i]), int(cols[i])) for i, c in enumerate(CLASS_NAMES)},
    }


def _counts(labels: np.ndarray) -> dict[str, int]:
    out = {c: int((labels == i).sum()) for i, c in enumerate(CLASS_NAMES)}
    out["none"] = int((labels == NONE).sum())
    return out


def _figure(path: Path, scan: SplitScan, labels: np.ndarray, model: ManeuverModel,
            params: ManeuverParams, confusion: dict | None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = labels >= 0
    e, lab = scan.endpoint[ok], labels[ok]
    if len(e) > params.figure_points:
        pick = np.sort(np.random.default_rng(params.seed).choice(len(e), params.figure_points,
                                                                 replace=False))
        e, lab = e[pick], lab[pick]
    colours = ("tab:green", "tab:blue", "tab:red", "tab:purple", "tab:orange", "tab:gray")
    panels = 2 if confusion is not None else 1
    fig = Figure(figsize=(7.0 * panels, 6.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, panels, 1)
    size = float(np.clip(3000.0 / max(len(e), 1), 1.0, 25.0))
    for code, name in enumerate(CLASS_NAMES):
        m = lab == code
        ax.scatter(e[m, 0], e[m, 1], s=size, c=colours[code], alpha=0.5, linewidths=0,
                   label=f"{name} ({int(m.sum())})", rasterized=True)
    cen = [(model.longitudinal, LONGITUDINAL), (model.lateral, LATERAL)]
    for centres, names in cen:
        for (x, y), m in zip(centres, names, strict=True):
            ax.scatter([x], [y], marker="X", s=120, c=colours[int(m)], edgecolors="black")
            ax.annotate(m.name.lower(), (x, y), textcoords="offset points", xytext=(6, 6),
                        fontsize=8)
    r = float(np.nanmax(np.abs(e))) if len(e) else 1.0
    a = math.radians(model.lateral_angle_deg)
    for sgn in (1, -1):
        ax.plot([0, r * math.cos(a)], [0, sgn * r * math.sin(a)], "k--", lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("endpoint x (m, AGENT heading)")
    ax.set_ylabel("endpoint y (m, left)")
    ax.set_title(f"train AGENT endpoints at 3 s (n={int(ok.sum())}), centres ×, "
                 f"±{model.lateral_angle_deg:g}°", fontsize=9)
    ax.legend(fontsize=7, markerscale=3, loc="best")
    if confusion is not None:
        ax2 = fig.add_subplot(1, 2, 2)
        cm = np.array(confusion["confusion"], dtype=float)
        norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
        ax2.imshow(norm, cmap="Blues", vmin=0, vmax=1)
        for i in range(cm.shape[0]):
            for j in range(cm.shape[1]):
                ax2.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", fontsize=8,
                         color="white" if norm[i, j] > 0.5 else "black")
        ticks = range(len(CLASS_NAMES))
        ax2.set_xticks(ticks, CLASS_NAMES, rotation=45, ha="right", fontsize=8)
        ax2.set_yticks(ticks, CLASS_NAMES, fontsize=8)
        ax2.set_xlabel("pseudo-label")
        ax2.set_ylabel("true (ground_truth.csv)")
        ax2.set_title(f"train agreement: accuracy {confusion['accuracy']}", fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", metadata={"Software": None}))


def run_maneuvers(shards_dir: str | Path, out_dir: str | Path,
                  dataset_root: str | Path | None = None,
                  params: ManeuverParams | None = None, splits: Iterable[str] = SPLITS,
                  progress: bool = True) -> dict:
    """Fit on `shards_dir/train`, label every split, write `out_dir`; return the metrics."""
    params = params or ManeuverParams()
    start = time.perf_counter()
    shards_dir, out = Path(shards_dir), Path(out_dir)
    splits = list(dict.fromkeys(["train", *splits]))
    for split in splits:  # fail before any work if a split is missing
        _split_folder(shards_dir, split)
    scans = {s: scan_split(shards_dir / s, params, s, progress) for s in splits}
    scan_seconds = time.perf_counter() - start
    _check_train(scans["train"], shards_dir / "train")
    model = fit_endpoints(scans["train"].endpoint, params, shards_dir / "train")

    truth = None
    if dataset_root is not None and (Path(dataset_root) / GROUND_TRUTH_FILE).exists():
        truth = read_ground_truth(Path(dataset_root) / GROUND_TRUTH_FILE)

    metrics: dict = {"fit_seconds": model.fit_seconds, "scan_seconds": round(scan_seconds, 3),
                     "splits": {}}
    with atomic_folder(out) as tmp:  # the label folder is one unit: old or new, never a mix
        train_labels, train_agreement = None, None
        for split, scan in scans.items():
            labels, groups = model.assign(scan.endpoint, scan.lane_change)
            true = None
            if truth is not None:
                known = truth.get(split, {})
                true = np.array([known.get(int(s), NONE) for s in scan.seq_id], dtype=np.int64)
            _write_parquet(tmp / f"{split}.parquet", labels_table(scan, labels, groups, true))
            m: dict = {"scenes": len(scan), "labelled": int((labels >= 0).sum()),
                       "counts": _counts(labels),
                       "groups": {GROUP_NAMES[g]: int((groups == g).sum()) for g in (0, 1)},
                       "lane_change_rule": int(scan.lane_change.sum())}
            if true is not None and split != "test":
                m["missing_ground_truth"] = int((true == NONE).sum())
                m["agreement"] = agreement(true, labels)
            metrics["splits"][split] = m
            if split == "train":
                train_labels, train_agreement = labels, m.get("agreement")

        atomic_write_json(tmp / CENTRES_FILE, model.centres_json())
        report = dict(model.report)
        report["train_scenes"] = len(scans["train"])
        report["train_assigned"] = metrics["splits"]["train"]["counts"]
        atomic_write_json(tmp / FIT_REPORT_FILE, report)
        if params.figure:
            _figure(tmp / FIGURE_FILE, scans["train"], train_labels, model, params,
                    train_agreement)
    metrics["params"] = asdict(params)
    metrics["seconds"] = round(time.perf_counter() - start, 3)
    return metrics
