"""A batch of scenes as flat tensors with global (offset) indices, and the collate that builds it.

Per-scene input (`collate`) is a dict of numpy arrays, scene frame, as the shards store them:

    feats (A, 20, 3) float32      dx, dy, valid per observed step (AGENT is actor 0)
    ctrs (A, 2)                   positions at step 19
    future (A, 30, 2), future_valid (A, 30) bool    optional (absent on test)
    node_ctrs (N, 2), node_feats (N, 2), turn (N, 2), control (N,), intersect (N,)
    pre_0 … pre_{S-1}, suc_0 … suc_{S-1}, left, right   (E, 2) int (u, v): u receives from v
    lane_idcs (N,)                optional: index of each node's lane in the scene's lane list
    d2i (N,) int                  optional: lane hops to the nearest intersection, -1 = none
    seq_id, maneuver (int), orig (2,) float64, theta (float), city (str)   optional, per scene

An optional key must be in every scene or in none (ValueError otherwise). Scenes are concatenated
in order, so every per-actor / per-node tensor is grouped by scene.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch import Tensor

from ssl_lanes.pipeline.shards import NUM_SCALES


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
    node_d2i: Tensor | None = None  # (ΣN,) int64 lane hops to an intersection, -1 = unreachable
    maneuver: Tensor | None = None  # (B,) int64 maneuver label, -1 = none
    seq_id: Tensor | None = None  # (B,) int64
    #: Scene frame → world: p_world = R(theta)ᵀ p_scene + orig (`scene_to_world`). Host-side
    #: float64 numpy, untouched by `to` / `pin_memory` (world coordinates need float64).
    orig: np.ndarray | None = None  # (B, 2) float64
    theta: np.ndarray | None = None  # (B,) float64
    city: list[str] | None = None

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

    def _map_tensors(self, fn: Callable[[Tensor], Tensor]) -> SceneBatch:
        changes: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                changes[f.name] = fn(value)
            elif isinstance(value, list) and all(isinstance(t, Tensor) for t in value):
                changes[f.name] = [fn(t) for t in value]
        return replace(self, **changes)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None,
           non_blocking: bool = False) -> SceneBatch:
        """Copy to `device`; `dtype`, if given, applies to the floating-point tensors only."""

        def move(t: Tensor) -> Tensor:
            cast = dtype if dtype is not None and t.is_floating_point() else None
            return t.to(device=device, dtype=cast, non_blocking=non_blocking)

        return self._map_tensors(move)

    def pin_memory(self) -> SceneBatch:
        """Page-locked copy (called by `DataLoader(pin_memory=True)`)."""
        return self._map_tensors(Tensor.pin_memory)

    def __reduce__(self) -> tuple:
        """Pickle the CPU tensors as one flat buffer per dtype, unpickled as views of it: a
        DataLoader worker then hands a batch over in ~3 shared-memory segments instead of ~30
        (each costs the receiving process ≈ 0.15 ms)."""
        state: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            state[f.name] = list(value) if isinstance(value, list) else value
        flat: dict[torch.dtype, list[Tensor]] = {}
        layout: list[tuple[str, int | None, torch.dtype, int, tuple[int, ...]]] = []
        sizes: dict[torch.dtype, int] = {}
        for name, index, t in _tensor_slots(state):
            if t.device.type != "cpu" or t.requires_grad:
                continue
            start = sizes.get(t.dtype, 0)
            layout.append((name, index, t.dtype, start, tuple(t.shape)))
            flat.setdefault(t.dtype, []).append(t.reshape(-1))
            sizes[t.dtype] = start + t.numel()
            _put(state, name, index, None)
        buffers = {dtype: torch.cat(ts) for dtype, ts in flat.items()}
        return _unpack_batch, (state, buffers, layout)


def _tensor_slots(state: dict[str, object]) -> list[tuple[str, int | None, Tensor]]:
    """(field, list index or None, tensor) for every tensor of a SceneBatch's field dict."""
    out: list[tuple[str, int | None, Tensor]] = []
    for name, value in state.items():
        if isinstance(value, Tensor):
            out.append((name, None, value))
        elif isinstance(value, list):
            out.extend((name, i, t) for i, t in enumerate(value) if isinstance(t, Tensor))
    return out


def _put(state: dict[str, object], name: str, index: int | None, value: object) -> None:
    if index is None:
        state[name] = value
    else:
        state[name][index] = value  # type: ignore[index]


def _unpack_batch(state: dict[str, object], buffers: dict[torch.dtype, Tensor],
                  layout: list[tuple[str, int | None, torch.dtype, int, tuple[int, ...]]]
                  ) -> SceneBatch:
    for name, index, dtype, start, shape in layout:
        numel = int(np.prod(shape, dtype=np.int64))
        _put(state, name, index, buffers[dtype][start:start + numel].view(shape))
    return SceneBatch(**state)  # type: ignore[arg-type]


def scene_to_world(points: np.ndarray, orig: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Scene-frame points (..., 2) → world: R(theta)ᵀ p + orig; orig (..., 2) and theta (...)
    broadcast against the points' leading dimensions (docs/format.md#scene-frame)."""
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    x, y = p[..., 0], p[..., 1]
    return np.stack([c * x + s * y, c * y - s * x], axis=-1) + orig


def _offsets(counts: np.ndarray) -> np.ndarray:
    off = np.zeros(counts.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=off[1:])
    return off


def _tensor(a: np.ndarray | None) -> Tensor | None:
    return None if a is None else torch.from_numpy(a)


def _cat(scenes: list[dict[str, np.ndarray]], key: str, dtype: type) -> Tensor:
    return torch.from_numpy(np.concatenate([s[key] for s in scenes]).astype(dtype, copy=False))


def _edges(scenes: list[dict[str, np.ndarray]], key: str, node_off: np.ndarray) -> Tensor:
    parts = [np.asarray(s[key]).reshape(-1, 2) for s in scenes]
    counts = np.array([p.shape[0] for p in parts])
    edges = np.concatenate(parts).astype(np.int64)
    edges += np.repeat(node_off[:-1], counts)[:, None]
    return torch.from_numpy(edges)


def _present(scenes: list[dict[str, np.ndarray]], key: str) -> bool:
    has = [key in s for s in scenes]
    if any(has) and not all(has):
        raise ValueError(f"either every scene or none has a {key}")
    return all(has)


def _per_scene(scenes: list[dict[str, np.ndarray]], key: str, dtype: type) -> np.ndarray | None:
    return np.array([s[key] for s in scenes], dtype=dtype) if _present(scenes, key) else None


def collate(scenes: list[dict[str, np.ndarray]]) -> SceneBatch:
    """Concatenate per-scene arrays (keys in the module docstring; the shards' `NUM_SCALES`
    dilation scales) into a `SceneBatch`."""
    num_actors = np.array([s["ctrs"].shape[0] for s in scenes])
    num_nodes = np.array([s["node_ctrs"].shape[0] for s in scenes])
    actor_off, node_off = _offsets(num_actors), _offsets(num_nodes)
    scene_ids = np.arange(len(scenes))
    feats = np.concatenate([s["feats"] for s in scenes]).astype(np.float32, copy=False)

    has_future = _present(scenes, "future")
    node_lane = None
    if _present(scenes, "lane_idcs"):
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
        pre=[_edges(scenes, f"pre_{k}", node_off) for k in range(NUM_SCALES)],
        suc=[_edges(scenes, f"suc_{k}", node_off) for k in range(NUM_SCALES)],
        left=_edges(scenes, "left", node_off),
        right=_edges(scenes, "right", node_off),
        actor_future=_cat(scenes, "future", np.float32) if has_future else None,
        actor_future_valid=_cat(scenes, "future_valid", np.bool_) if has_future else None,
        node_lane=node_lane,
        node_d2i=_cat(scenes, "d2i", np.int64) if _present(scenes, "d2i") else None,
        maneuver=_tensor(_per_scene(scenes, "maneuver", np.int64)),
        seq_id=_tensor(_per_scene(scenes, "seq_id", np.int64)),
        orig=_per_scene(scenes, "orig", np.float64),
        theta=_per_scene(scenes, "theta", np.float64),
        city=[str(s["city"]) for s in scenes] if _present(scenes, "city") else None,
    )
