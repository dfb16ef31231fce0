"""Streaming scenes from the Parquet shards of one split, for training and evaluation.

`ShardDataset` yields per-scene dicts in the layout `collate` expects; `make_loader` wraps it in a
`DataLoader` that batches with `collate`.

Order. A unit of work is one (shard file, row group). Each epoch defines ONE global scene order,
the same in every process: with `shuffle`, the units are permuted with `(seed, epoch)` and the
scenes are shuffled within consecutive windows of `mix_units` units (a shuffle buffer spanning
that many row groups); without it, shard order. DDP rank r takes the r-th contiguous slice of
that order; within a rank, consecutive blocks of `block_size` scenes are dealt round-robin to the
DataLoader workers. With a `block_size` that is a multiple of the batch size (`make_loader`
insists when there are several workers) the batches are the same for any number of workers;
their order is too when `block_size` equals the batch size, at the price of every worker
decoding every row group (decoding is most of the loader's time). The default, 256 = two 128-scene
row groups = one shuffle window, decodes each row group about once.

DDP. With `drop_remainder` (the default when shuffling) every rank yields exactly
`total // world_size` scenes: the `total % world_size` scenes at the end of the epoch's order are
dropped — different ones each epoch, none when the split divides evenly. Worker w of every rank
then holds the same number of scenes, so every rank yields the same number of batches
(`num_batches`) and collectives cannot hang. Without it (evaluation) the ranks' slices differ by
at most one scene and every scene is yielded exactly once over all ranks.

On-the-fly options, all deterministic functions of `seed` and the scene's seq_id:

- `selection` (`SceneSelection`, the paper's analysis settings): which scenes of the split are
  used at all — an exact fraction, one city plus a fraction of the other, only some maneuver
  classes, or straight-at-same-speed scenes twice as frequent as each other class. A function of
  the seq ids (and labels) only, never of the seed: one fixed subset for every seed of a table row,
  every epoch and every world size.
- `rotation`: rotate each scene about the scene origin by an angle drawn per (seq_id, epoch):
  uniform in [0, 2π) (`random`) or k·30°, k uniform in 0..11 (`discrete12`, the paper's 12
  orientations). Every scene-frame vector rotates — feats dx/dy (validity kept), ctrs, future,
  node_ctrs, node_feats — and `theta` becomes theta + angle with `orig` unchanged, so
  `scene_to_world` still maps the rotated frame to the same world points.
- `noise` (validation, docs/method.md#validation-noise): each actor (target `agents`) or each lane
  node (`lanes`) is picked with probability `prob`. A picked actor's observed positions get i.i.d.
  N(0, σ²) per coordinate at its valid steps; `ctrs` (step 19) moves with them and the
  displacements are recomputed from the noisy positions (the first valid step stays 0, validity
  and the future are untouched). A picked node is translated: `node_ctrs` gets the noise,
  `node_feats` (the segment vector) is unchanged. The scene frame (orig, theta) stays the clean
  one; isotropic noise has the same law in either frame. Noise does not depend on the epoch: the
  same noisy validation set every pass. Applied before rotation.
- `labels`: the maneuvers stage's table (`read_labels`) joined by seq_id into `maneuver`; a scene
  missing from the table is a DataError (the table is for another split or stale shards).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.params import (
    CityName,
    EvaluateParams,
    ManeuverBalance,
    NoiseTarget,
    Rotation,
    TrainParams,
)
from ssl_lanes.pipeline.shards import (
    NUM_SCALES,
    SCALAR_FIELDS,
    ShardLayout,
    ShardRows,
    check_schema,
    read_row_group,
    shard_paths,
)
from ssl_lanes.pipeline.types import Maneuver

from .batch import collate

#: Shard array columns a scene dict carries (what `collate` reads).
SCENE_COLUMNS: tuple[str, ...] = (
    "feats", "ctrs", "future", "future_valid", "node_ctrs", "node_feats", "turn", "control",
    "intersect", "lane_idcs", "d2i", *(f"pre_{s}" for s in range(NUM_SCALES)),
    *(f"suc_{s}" for s in range(NUM_SCALES)), "left", "right",
)
_MASK64 = (1 << 64) - 1
# hash stream tags: independent draws from the same (seq_id, seed)
_FRACTION, _ROTATION, _NOISE = 1, 2, 3


#: The paper's "difficult" maneuvers: turns and lane changes.
DIFFICULT = (Maneuver.TURN_LEFT, Maneuver.TURN_RIGHT, Maneuver.LANE_CHANGE)


@dataclass(frozen=True)
class SceneSelection:
    """Which scenes of a split a run uses, as a deterministic function of seq id and label.

    Applied in this order, each step keeping scenes by the rank of a seed-free hash of the seq id
    (so a smaller fraction keeps a subset of a larger one):
    - `fraction`: exactly round(fraction · n) of the n scenes.
    - `city`: every scene of this city, plus exactly round(other_city_fraction · m) of the m
      scenes of the other cities (other_city_fraction 0: this city only).
    - `classes`: only scenes whose label is one of these codes (labels: the `label_column` of the
      maneuvers stage's table — `maneuver`, the pseudo-label, or `truth`, the synthetic truth).
    - `balance` "straight2x": every maintain_speed scene, and of every other class at most half
      as many scenes as maintain_speed has; unlabelled scenes are dropped.
    """

    fraction: float = 1.0
    city: CityName | None = None
    other_city_fraction: float = 1.0
    classes: tuple[int, ...] | None = None
    balance: ManeuverBalance = "none"
    label_column: str = "maneuver"

    def __post_init__(self) -> None:
        if not 0.0 < self.fraction <= 1.0 or not 0.0 <= self.other_city_fraction <= 1.0:
            raise ConfigError("selection: fraction must be in (0, 1], "
                              "other_city_fraction in [0, 1]")

    @property
    def needs_labels(self) -> bool:
        return self.classes is not None or self.balance != "none"

    @property
    def needs_city(self) -> bool:
        return self.city is not None

    def keep(self, seq_ids: np.ndarray, cities: np.ndarray | None = None,
             labels: np.ndarray | None = None) -> np.ndarray:
        """(n,) bool: the selected scenes of a split with these seq ids, cities and labels."""
        keep = _take(seq_ids, np.ones(seq_ids.shape, bool), self.fraction)
        if self.city is not None:
            if cities is None:
                raise ValueError("selecting by city needs the scenes' cities")
            home = cities == self.city
            keep &= home | _take(seq_ids, keep & ~home, self.other_city_fraction)
        if self.needs_labels and labels is None:
            raise ValueError("selecting by maneuver needs the scenes' labels")
        if self.classes is not None:
            keep &= np.isin(labels, np.asarray(self.classes))
        if self.balance == "straight2x":
            keep &= labels >= 0
            straight = keep & (labels == Maneuver.MAINTAIN_SPEED)
            cap = int(straight.sum()) // 2
            out = straight.copy()
            for code in np.unique(labels[keep & ~straight]):
                group = keep & (labels == code)
                out |= _take(seq_ids, group, min(1.0, cap / max(int(group.sum()), 1)))
            keep = out
        return keep


def _take(seq_ids: np.ndarray, among: np.ndarray, fraction: float) -> np.ndarray:
    """(n,) bool: exactly round(fraction · k) of the k scenes in `among`, those of lowest
    seed-free hash rank (ties by seq id)."""
    idx = np.flatnonzero(among)
    count = int(round(fraction * idx.size))
    out = np.zeros(among.shape, bool)
    if count:
        order = np.lexsort((seq_ids[idx], uniform_hash(seq_ids[idx], _FRACTION)))
        out[idx[order[:count]]] = True
    return out


@dataclass(frozen=True)
class Noise:
    """Validation noise (docs/method.md#validation-noise): σ (m), agents | lanes, pick prob
    (checked in `EvaluateParams`)."""

    sigma: float
    target: NoiseTarget = "agents"
    prob: float = 0.25


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def uniform_hash(seq_ids: np.ndarray, *keys: int) -> np.ndarray:
    """Deterministic uniform [0, 1) per seq id, decorrelated across `keys` (seed, epoch, tag)."""
    with np.errstate(over="ignore"):
        h = _mix64(np.asarray(seq_ids, dtype=np.int64).astype(np.uint64))
        for k in keys:
            h = _mix64(h ^ _mix64(np.full(h.shape, k & _MASK64, dtype=np.uint64)))
    return (h >> np.uint64(11)).astype(np.float64) * 2.0**-53


def rotate_scene(scene: dict, angle: float) -> dict:
    """The scene rotated by `angle` (rad) about the scene origin, theta += angle (module doc)."""
    c, s = np.cos(angle), np.sin(angle)
    rot_t = np.array([[c, s], [-s, c]])  # row vectors: v @ R(angle)ᵀ
    out = dict(scene)
    feats = scene["feats"].copy()
    feats[..., :2] = feats[..., :2] @ rot_t.astype(feats.dtype)
    out["feats"] = feats
    for key in ("ctrs", "future", "node_ctrs", "node_feats"):
        if key in scene:
            out[key] = scene[key] @ rot_t.astype(scene[key].dtype)
    out["theta"] = float(scene["theta"]) + angle
    return out


def perturb_scene(scene: dict, noise: Noise, rng: np.random.Generator) -> dict:
    """The scene with validation noise on its actors' tracks or lane nodes (see module doc)."""
    out = dict(scene)
    if noise.target == "lanes":
        ctrs = scene["node_ctrs"]
        picked = rng.random(ctrs.shape[0]) < noise.prob
        eps = rng.normal(0.0, noise.sigma, ctrs.shape) * picked[:, None]
        out["node_ctrs"] = (ctrs + eps).astype(ctrs.dtype)
        return out
    feats = scene["feats"]
    valid = feats[..., 2] > 0
    picked = rng.random(feats.shape[0]) < noise.prob
    eps = rng.normal(0.0, noise.sigma, (*feats.shape[:2], 2)) * (valid & picked[:, None])[..., None]
    pairs = (valid[:, 1:] & valid[:, :-1])[..., None]
    noisy = feats.copy()
    noisy[:, 1:, :2] += ((eps[:, 1:] - eps[:, :-1]) * pairs).astype(feats.dtype)
    out["feats"] = noisy
    out["ctrs"] = (scene["ctrs"] + eps[:, -1]).astype(scene["ctrs"].dtype)
    return out


@dataclass(frozen=True)
class _Unit:
    path: int  # index into ShardDataset.paths
    row_group: int
    rows: np.ndarray  # (n,) kept row indices within the row group
    seq_ids: np.ndarray  # (row group size,) every row's seq id
    maneuver: np.ndarray | None  # (row group size,) int64 joined labels


def _join_labels(seq_ids: np.ndarray, labels: pa.Table, where: Path,
                 column: str = "maneuver") -> np.ndarray:
    """The labels table's `column` for each of `seq_ids` (DataError naming missing ids)."""
    ids = labels.column("seq_id").to_numpy()
    codes = labels.column(column).to_numpy().astype(np.int64)
    order = np.argsort(ids, kind="stable")
    ids, codes = ids[order], codes[order]
    at = np.minimum(np.searchsorted(ids, seq_ids), max(ids.size - 1, 0))
    found = ids[at] == seq_ids if ids.size else np.zeros(seq_ids.shape, bool)
    if not found.all():
        missing = seq_ids[~found][:5].tolist()
        raise DataError(where, f"seq ids {missing} are not in the maneuver labels table: "
                               "labels from another split, or re-run `ssl-lanes maneuvers`")
    return codes[at]


class ShardDataset(IterableDataset):
    """Scenes of one split folder of shards, streamed by row group (see the module docstring)."""

    def __init__(self, folder: str | Path, *, shuffle: bool = True, seed: int = 0,
                 selection: SceneSelection | None = None, rotation: Rotation = "none",
                 noise: Noise | None = None,
                 labels: pa.Table | None = None, rank: int | None = None,
                 world_size: int | None = None, drop_remainder: bool | None = None,
                 mix_units: int = 2, block_size: int = 256,
                 columns: Sequence[str] = SCENE_COLUMNS) -> None:
        if mix_units < 1 or block_size < 1:
            raise ConfigError("mix_units and block_size must be >= 1")
        ddp = dist.is_available() and dist.is_initialized()
        if rank is None:
            rank = dist.get_rank() if ddp else 0
        if world_size is None:
            world_size = dist.get_world_size() if ddp else 1
        if not 0 <= rank < world_size:
            raise ConfigError(f"rank {rank} outside world size {world_size}")
        self.folder = Path(folder)
        self.paths = shard_paths(self.folder)
        if not self.paths:
            raise DataError(self.folder, "no part-*.parquet shards")
        self.shuffle, self.seed = shuffle, seed
        self.selection = selection or SceneSelection()
        self.rotation, self.noise = rotation, noise
        self.rank, self.world_size = rank, world_size
        self.drop_remainder = shuffle if drop_remainder is None else drop_remainder
        self.mix_units, self.block_size = mix_units, block_size
        self.columns = [*(f.name for f in SCALAR_FIELDS), *columns]
        self.units = self._scan(labels)
        self.total = int(sum(u.rows.size for u in self.units))
        # shared memory, so that `set_epoch` reaches persistent DataLoader workers
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()

    @classmethod
    def for_training(cls, folder: str | Path, params: TrainParams,
                     labels: pa.Table | None = None, **kw: Any) -> ShardDataset:
        """Shuffled, remainder-dropping dataset with `params`' seed, scene selection (fraction,
        city, maneuver balance) and rotation."""
        return cls(folder, shuffle=True, seed=params.seed, selection=training_selection(params),
                   rotation=params.rotation, labels=labels, **kw)

    @classmethod
    def for_evaluation(cls, folder: str | Path, params: EvaluateParams,
                       labels: pa.Table | None = None, **kw: Any) -> ShardDataset:
        """Every scene once, shard order, with `params`' validation noise (if σ > 0)."""
        noise = (Noise(params.noise_sigma, params.noise_target, params.noise_prob)
                 if params.noise_sigma > 0 else None)
        return cls(folder, shuffle=False, seed=params.seed, noise=noise, labels=labels,
                   selection=evaluation_selection(params), **kw)

    def _scan(self, labels: pa.Table | None) -> list[_Unit]:
        """Row groups and their seq ids (one or two columns read per file); the selection is
        applied over the whole split, the labels joined."""
        sel = self.selection
        if sel.needs_labels and labels is None:
            raise ConfigError("this scene selection needs the maneuver labels table")
        columns = ["seq_id", "city"] if sel.needs_city else ["seq_id"]
        ids, cities, sizes = [], [], []
        for path in self.paths:
            try:
                pf = pq.ParquetFile(path)
            except (OSError, pa.ArrowInvalid) as exc:
                raise DataError(path, f"not a readable Parquet shard ({exc})") from None
            check_schema(path, pf)
            layout = ShardLayout.of_schema(pf.schema_arrow)
            if path == self.paths[0]:
                #: The split's horizons and optional columns (the same in every shard).
                self.layout = layout
            elif (layout.obs_steps, layout.future_steps) != (self.layout.obs_steps,
                                                             self.layout.future_steps):
                raise DataError(path, f"{layout.obs_steps} observed / {layout.future_steps} "
                                      f"future steps, but {self.paths[0].name} has "
                                      f"{self.layout.obs_steps} / {self.layout.future_steps}")
            table = pf.read(columns=columns)
            ids.append(table.column("seq_id").to_numpy())
            if sel.needs_city:
                cities.append(table.column("city").to_numpy(zero_copy_only=False))
            sizes.append([pf.metadata.row_group(g).num_rows
                          for g in range(pf.metadata.num_row_groups)])
        split_ids = np.concatenate(ids)
        maneuver = None if labels is None else _join_labels(split_ids, labels, self.folder)
        keep = sel.keep(split_ids, np.concatenate(cities) if sel.needs_city else None,
                        _join_labels(split_ids, labels, self.folder, sel.label_column)
                        if sel.needs_labels else None)
        units, start = [], 0
        for p, file_sizes in enumerate(sizes):
            for g, n in enumerate(file_sizes):
                sl = slice(start, start + n)
                units.append(_Unit(p, g, np.flatnonzero(keep[sl]), split_ids[sl],
                                   None if maneuver is None else maneuver[sl]))
                start += n
        return units

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's order and rotations (call before iterating the loader)."""
        self._epoch.fill_(int(epoch))

    @property
    def epoch(self) -> int:
        return int(self._epoch)

    def _rank_bounds(self) -> tuple[int, int]:
        if self.drop_remainder:
            per = self.total // self.world_size
            return self.rank * per, (self.rank + 1) * per
        n, r = self.total, self.rank
        return n * r // self.world_size, n * (r + 1) // self.world_size

    def num_scenes(self, per_rank: bool = True) -> int:
        """Scenes per epoch (after `fraction`), for this rank or over all ranks."""
        if not per_rank:
            return self.total - (self.total % self.world_size if self.drop_remainder else 0)
        start, stop = self._rank_bounds()
        return stop - start

    def _worker_positions(self, worker: int, num_workers: int) -> np.ndarray:
        """Positions in this rank's slice of the epoch order that worker `worker` yields."""
        start, stop = self._rank_bounds()
        pos = np.arange(start, stop)
        block = (pos - start) // self.block_size
        return pos[block % num_workers == worker]

    def num_batches(self, batch_size: int, num_workers: int = 0) -> int:
        """Batches this rank yields per epoch through `make_loader(self, batch_size, num_workers)`
        (the same on every rank with `drop_remainder`)."""
        return sum(-(-self._worker_positions(w, max(num_workers, 1)).size // batch_size)
                   for w in range(max(num_workers, 1)))

    def epoch_order(self, epoch: int) -> tuple[np.ndarray, np.ndarray]:
        """The epoch's global scene order over all ranks: (unit index, row in its row group)."""
        unit_of = np.arange(len(self.units))
        if self.shuffle:
            rng = np.random.default_rng([self.seed, epoch])
            unit_of = rng.permutation(len(self.units))
        sizes = np.array([self.units[u].rows.size for u in unit_of], dtype=np.int64)
        units = np.repeat(unit_of, sizes)
        rows = (np.concatenate([self.units[u].rows for u in unit_of]) if unit_of.size
                else np.zeros(0, np.int64))
        if self.shuffle:
            window = np.repeat(np.arange(unit_of.size) // self.mix_units, sizes)
            order = np.lexsort((rng.random(units.size), window))
            units, rows = units[order], rows[order]
        return units, rows

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        epoch = self.epoch
        units, rows = self.epoch_order(epoch)
        pos = self._worker_positions(worker, num_workers)
        files: dict[int, pq.ParquetFile] = {}
        cache: OrderedDict[int, tuple[ShardRows, np.ndarray | None]] = OrderedDict()
        for u, i in zip(units[pos].tolist(), rows[pos].tolist(), strict=True):
            if u not in cache:
                cache[u] = self._load(u, epoch, files)
                if len(cache) > 2 * self.mix_units:
                    cache.popitem(last=False)
            data, angles = cache[u]
            yield self._scene(self.units[u], data, i, None if angles is None else angles[i])

    def _load(self, u: int, epoch: int, files: dict[int, pq.ParquetFile]
              ) -> tuple[ShardRows, np.ndarray | None]:
        """Decode unit `u`; its rows' rotation angles for `epoch` (None without rotation)."""
        unit = self.units[u]
        if unit.path not in files:
            files[unit.path] = pq.ParquetFile(self.paths[unit.path])
        data = read_row_group(files[unit.path], unit.row_group, self.columns)
        if self.rotation == "none":
            return data, None
        draw = uniform_hash(unit.seq_ids, self.seed, epoch, _ROTATION)
        if self.rotation == "discrete12":
            return data, np.floor(draw * 12.0) * (np.pi / 6.0)
        return data, draw * (2.0 * np.pi)

    def _scene(self, unit: _Unit, data: ShardRows, i: int, angle: float | None) -> dict:
        scene = data.scene(i)
        if unit.maneuver is not None:
            scene["maneuver"] = int(unit.maneuver[i])
        if self.noise is not None:
            rng = np.random.default_rng([self.seed, int(scene["seq_id"]), _NOISE])
            scene = perturb_scene(scene, self.noise, rng)
        if angle is not None:
            scene = rotate_scene(scene, float(angle))
        return scene


def training_selection(params: TrainParams) -> SceneSelection:
    """The train split's scenes: `fraction`, `city` + `other_city_fraction`, `maneuver_balance`."""
    return SceneSelection(fraction=params.fraction, city=params.city,
                          other_city_fraction=params.other_city_fraction,
                          balance=params.maneuver_balance)


def evaluation_selection(params: EvaluateParams) -> SceneSelection:
    """The validation scenes scored: `city` only, and `subset` difficult (turns and lane changes
    by pseudo-label) or difficult_truth (by the synthetic ground truth)."""
    classes = None if params.subset == "all" else tuple(int(m) for m in DIFFICULT)
    return SceneSelection(city=params.city, other_city_fraction=0.0, classes=classes,
                          label_column="truth" if params.subset == "difficult_truth"
                          else "maneuver")


def make_loader(dataset: ShardDataset, batch_size: int, num_workers: int = 0, *,
                pin_memory: bool | None = None, prefetch_factor: int | None = None
                ) -> DataLoader:
    """A DataLoader batching `dataset` with `collate`; workers persist across epochs, memory is
    pinned when CUDA is available (unless `pin_memory` says otherwise)."""
    if num_workers > 1 and dataset.block_size % batch_size:
        raise ConfigError(f"dataset block_size {dataset.block_size} must be a multiple of the "
                          f"batch size {batch_size} with several workers (see data.py)")
    return DataLoader(
        dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=collate,
        pin_memory=torch.cuda.is_available() if pin_memory is None else pin_memory,
        persistent_workers=num_workers > 0,
        prefetch_factor=prefetch_factor if num_workers > 0 else None,
    )
