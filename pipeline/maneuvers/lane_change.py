"""The lane-change rule (docs/labels.md#lane-change), from the lane graph stored in a shard scene
(no map access), vectorised over the scene's lane nodes.

The lane nearest the start (origin, heading +x) and the lane nearest the end (heading future[28] →
future[29], or over the last `heading_baseline` metres when the AGENT is slow), each among
heading-aligned lanes (`heading_tolerance_deg`) by point-to-segment distance to the node segments,
are distinct — no end lane is a start lane or on a start lane's successor chain — both distances
are ≤ `lane_width`, neither lane has a turn node, and the end lane is a left/right neighbour
(recorded on either side) of the start lane or of a lane up to `successor_hops` successors down
its chain. Lanes within `tie_margin` of the nearest one count as nearest too: lanes overlap where
they fork or merge, and an AGENT on either branch followed its lane.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from ssl_lanes.params import ManeuverLabelsParams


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
                     params: ManeuverLabelsParams) -> bool:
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
