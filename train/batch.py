"""A batch of scenes as flat tensors with global (offset) indices, and the collate that builds it.

Per-scene input (`collate`) is a dict of numpy arrays, scene frame, as the shards store them:

    feats (A, 20, 3) float32      dx, dy, valid per observed step (AGENT is actor 0)
    ctrs (A, 2)                   positions at step 19
    future (A, 30, 2), future_valid (A, 30) bool    optional (absent on test)
    node_ctrs (N, 2), node_feats (N, 2), turn (N, 2), control (N,), intersect (N,)
    pre_0 … pre_{S-1}, suc_0 … suc_{S-1}, left, right   (E, 2) int (u, v): u receives from v
    lane_idcs (N,)                optional: index of each node's lane in the scene's lane list

Scenes are concatenated in order, so every per-actor / per-node tensor is grouped by scene.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor


@dataclass
class SceneBatch:
    """B scenes flattened; node and edge indices are global over the batch."""

    num_scenes: int
    actor_feats: Tensor  # (ΣA, 3, 20) float: channels dx, dy, valid
    actor_ctrs: Tensor  # (ΣA, 2) float
    actor_scene: Tensor  # (ΣA,) int64, non-decreasing
    actor_offsets: Tensor  # (B + 1,) int64: scene b owns actors [off[b], off[b + 1])
    node_ctrs: Tensor  # (ΣN, 2) float
    node_feats: Tensor  # (ΣN, 2) float
    node_turn: Tensor  # (ΣN, 2) float: LEFT [1, 0], RIGHT [0, 1]
    node_control: Tensor  # (ΣN,) bool
    node_intersect: Tensor  # (ΣN,) bool
    node_scene: Tensor  # (ΣN,) int64, non-decreasing
    node_offsets: Tensor  # (B + 1,) int64
    pre: list[Tensor]  # per scale (E, 2) int64 (u, v)
    suc: list[Tensor]
    left: Tensor  # (E, 2) int64
    right: Tensor
    actor_future: Tensor | None = None  # (ΣA, 30, 2) float
    actor_future_valid: Tensor | None = None  # (ΣA, 30) bool
    node_lane: Tensor | None = None  # (ΣN,) int64 lane index, global over the batch

    @property
    def num_actors(self) -> int:
        return self.actor_ctrs.shape[0]

    @property
    def num_nodes(self) -> int:
        return self.node_ctrs.shape[0]

    @property
    def agent_index(self) -> Tensor:
        """(B,) global index of each scene's AGENT (its first actor)."""
        return self.actor_offsets[:-1]

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> SceneBatch:
        """Copy to `device`; `dtype`, if given, applies to the floating-point tensors only."""

        def move(t: Tensor) -> Tensor:
            cast = dtype if dtype is not None and t.is_floating_point() else None
            return t.to(device=device, dtype=cast)

        changes: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                changes[f.name] = move(value)
            elif isinstance(value, list):
                changes[f.name] = [move(t) for t in value]
        return replace(self, **changes)


def _offsets(counts: np.ndarray) -> np.ndarray:
    off = np.zeros(counts.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=off[1:])
    return off


def _cat(scenes: list[dict[str, np.ndarray]], key: str, dtype: type) -> Tensor:
    return torch.from_numpy(np.concatenate([s[key] for s in scenes]).astype(dtype, copy=False))


def _edges(scenes: list[dict[str, np.ndarray]], key: str, node_off: np.ndarray) -> Tensor:
    parts = [np.asarray(s[key]).reshape(-1, 2) for s in scenes]
    counts = np.array([p.shape[0] for p in parts])
    edges = np.concatenate(parts).astype(np.int64)
    edges += np.repeat(node_off[:-1], counts)[:, None]
    return torch.from_numpy(edges)


def collate(scenes: list[dict[str, np.ndarray]], num_scales: int = 6) -> SceneBatch:
    """Concatenate per-scene arrays (keys in the module docstring) into a `SceneBatch`."""
    num_actors = np.array([s["ctrs"].shape[0] for s in scenes])
    num_nodes = np.array([s["node_ctrs"].shape[0] for s in scenes])
    actor_off, node_off = _offsets(num_actors), _offsets(num_nodes)
    scene_ids = np.arange(len(scenes))
    feats = np.concatenate([s["feats"] for s in scenes]).astype(np.float32, copy=False)

    has_future = ["future" in s for s in scenes]
    if any(has_future) and not all(has_future):
        raise ValueError("either every scene or none has a future")
    node_lane = None
    if all("lane_idcs" in s for s in scenes):
        lanes = [np.asarray(s["lane_idcs"], dtype=np.int64) for s in scenes]
        lane_off = _offsets(np.array([lane.max() + 1 if lane.size else 0 for lane in lanes]))
        node_lane = torch.from_numpy(np.concatenate(lanes) + np.repeat(lane_off[:-1], num_nodes))

    return SceneBatch(
        num_scenes=len(scenes),
        actor_feats=torch.from_numpy(np.ascontiguousarray(feats.transpose(0, 2, 1))),
        actor_ctrs=_cat(scenes, "ctrs", np.float32),
        actor_scene=torch.from_numpy(np.repeat(scene_ids, num_actors)),
        actor_offsets=torch.from_numpy(actor_off),
        node_ctrs=_cat(scenes, "node_ctrs", np.float32),
        node_feats=_cat(scenes, "node_feats", np.float32),
        node_turn=_cat(scenes, "turn", np.float32),
        node_control=_cat(scenes, "control", np.bool_),
        node_intersect=_cat(scenes, "intersect", np.bool_),
        node_scene=torch.from_numpy(np.repeat(scene_ids, num_nodes)),
        node_offsets=torch.from_numpy(node_off),
        pre=[_edges(scenes, f"pre_{k}", node_off) for k in range(num_scales)],
        suc=[_edges(scenes, f"suc_{k}", node_off) for k in range(num_scales)],
        left=_edges(scenes, "left", node_off),
        right=_edges(scenes, "right", node_off),
        actor_future=_cat(scenes, "future", np.float32) if all(has_future) else None,
        actor_future_valid=_cat(scenes, "future_valid", np.bool_) if all(has_future) else None,
        node_lane=node_lane,
    )


def random_scene(rng: np.random.Generator, num_lanes: int = 8, num_actors: int = 4,
                 nodes_per_lane: int = 9, num_scales: int = 6, extent: float = 100.0,
                 with_future: bool = True) -> dict[str, np.ndarray]:
    """A random scene in the `collate` layout, for tests and benchmarks (not a realistic map).

    Lanes are gently curved chains of `nodes_per_lane` segments placed uniformly in the square
    ±`extent`; each lane has 0–2 random successor lanes; pre/suc are dilated to hop counts
    1, 2, 4, … like the real shards; about 40 % of the nodes get a left and a right neighbour.
    Actors start near random lane nodes (anywhere if there is none) with contiguous histories
    and futures of random length.
    """
    k = nodes_per_lane
    start = rng.uniform(-extent, extent, (num_lanes, 1, 2))
    heading = rng.uniform(-np.pi, np.pi, (num_lanes, 1)) + np.cumsum(
        rng.normal(0.0, 0.05, (num_lanes, k)), axis=1)
    step = rng.uniform(1.5, 3.5, (num_lanes, 1, 1)) * np.stack([np.cos(heading),
                                                                 np.sin(heading)], -1)
    points = np.concatenate([start, start + np.cumsum(step, axis=1)], axis=1)
    n = num_lanes * k
    node_ctrs = ((points[:, 1:] + points[:, :-1]) / 2).reshape(n, 2)
    node_feats = step.reshape(n, 2)

    first = np.arange(num_lanes) * k
    within = np.arange(n).reshape(num_lanes, k)
    src = [within[:, 1:].ravel()]  # suc: u = node, v = next node (u receives from v)
    dst = [within[:, :-1].ravel()]
    num_suc = rng.choice(3, num_lanes, p=[0.15, 0.65, 0.2]) * (num_lanes > 1)
    lane = np.repeat(np.arange(num_lanes), num_suc)
    nxt = (lane + rng.integers(1, max(num_lanes, 2), lane.shape[0])) % max(num_lanes, 1)
    dst.append(first[lane] + k - 1)
    src.append(first[nxt])
    a = sp.csr_matrix((np.ones(sum(x.size for x in src)), (np.concatenate(dst),
                                                           np.concatenate(src))), shape=(n, n))
    a.data[:] = 1.0
    scene: dict[str, np.ndarray] = {}
    for s in range(num_scales):
        coo = a.tocoo()
        suc = np.stack([coo.row, coo.col], 1).astype(np.int32)
        scene[f"suc_{s}"] = suc
        scene[f"pre_{s}"] = suc[:, ::-1].copy()
        a = a @ a
        a.data[:] = 1.0
    for side in ("left", "right"):
        u = np.flatnonzero(rng.random(n) < 0.4)
        scene[side] = np.stack([u, rng.integers(0, max(n, 1), u.size)], 1).astype(np.int32)

    hist = rng.integers(1, 21, num_actors)
    feats = np.zeros((num_actors, 20, 3), np.float32)
    steps = np.arange(20)
    valid = steps >= 20 - hist[:, None]
    vel = rng.normal([1.0, 0.0], 0.5, (num_actors, 1, 2))
    feats[..., :2] = (vel + rng.normal(0.0, 0.1, (num_actors, 20, 2))) * valid[..., None]
    feats[np.arange(num_actors), 20 - hist, :2] = 0.0
    feats[..., 2] = valid
    near = (node_ctrs[rng.integers(0, n, num_actors)] if n
            else rng.uniform(-extent, extent, (num_actors, 2)))
    ctrs = near + rng.normal(0.0, 1.0, (num_actors, 2))
    scene.update(
        feats=feats,
        ctrs=ctrs.astype(np.float32),
        node_ctrs=node_ctrs.astype(np.float32),
        node_feats=node_feats.astype(np.float32),
        turn=np.eye(3, 2, dtype=np.float32)[rng.integers(0, 3, n)],
        control=rng.random(n) < 0.2,
        intersect=rng.random(n) < 0.2,
        lane_idcs=np.repeat(np.arange(num_lanes), k),
    )
    if with_future:
        fut = ctrs[:, None, :] + np.cumsum(vel + rng.normal(0.0, 0.2, (num_actors, 30, 2)), 1)
        scene["future"] = fut.astype(np.float32)
        scene["future_valid"] = np.arange(30) < rng.integers(1, 31, num_actors)[:, None]
    return scene
