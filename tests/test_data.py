"""ShardDataset / make_loader / collate on a tiny dataset built by the real pipeline."""

from __future__ import annotations

import typing
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch

from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.params import (
    CityName,
    EvaluateParams,
    ManeuverLabelsParams,
    TrainParams,
    load_params,
)
from ssl_lanes.pipeline.maneuvers.labels import read_labels
from ssl_lanes.pipeline.maneuvers.stage import run_maneuvers
from ssl_lanes.pipeline.shards import iter_scenes
from ssl_lanes.testing import synthetic_shards
from ssl_lanes.train.batch import SceneBatch, collate, scene_to_world
from ssl_lanes.train.data import (
    DIFFICULT,
    Noise,
    SceneSelection,
    ShardDataset,
    make_loader,
    perturb_scene,
    rotate_scene,
)

GEOMETRY = ("feats", "ctrs", "future", "node_ctrs", "node_feats")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """shards/{train,val,test}: 48 / 12 / 6 scenes, 16 per shard, 8 per row group; labels/."""
    base = tmp_path_factory.mktemp("data")
    root, shards = base / "root", base / "shards"
    synthetic_shards(root, shards, seed=1, counts={"train": 48, "val": 12, "test": 6},
                     splits=("train", "val", "test"), shard_size=16, row_group_size=8)
    run_maneuvers(shards, base / "labels", root,
                  params=ManeuverLabelsParams(figure=False, n_init=2), progress=False)
    return base


def _direct(data: Path, split: str = "train") -> dict[int, dict]:
    return {int(s["seq_id"]): s for s in iter_scenes(data / "shards" / split)}


def _ids(dataset: ShardDataset) -> list[int]:
    return [int(s["seq_id"]) for s in dataset]


def _loader_ids(dataset: ShardDataset, batch_size: int, workers: int) -> list[list[int]]:
    return [b.seq_id.tolist() for b in make_loader(dataset, batch_size, workers)]


def assert_batches_equal(a: SceneBatch, b: SceneBatch) -> None:
    for f in fields(SceneBatch):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, torch.Tensor):
            assert torch.equal(x, y), f.name
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        elif isinstance(x, list) and x and isinstance(x[0], torch.Tensor):
            assert all(torch.equal(u, v) for u, v in zip(x, y, strict=True)), f.name
        else:
            assert x == y, f.name


@pytest.mark.parametrize("workers", [0, 2])
def test_every_scene_once_per_epoch(data: Path, workers: int) -> None:
    every = sorted(_direct(data))
    ds = ShardDataset(data / "shards/train", seed=3, block_size=8)
    assert ds.num_scenes() == ds.num_scenes(per_rank=False) == len(every) == 48
    loader = make_loader(ds, 4, workers)
    epochs = []
    for epoch in (0, 1):  # persistent workers must see set_epoch
        ds.set_epoch(epoch)
        batches = [b.seq_id.tolist() for b in loader]
        assert len(batches) == ds.num_batches(4, workers) == 12
        epochs.append(sum(batches, []))
        assert sorted(epochs[-1]) == every
    assert epochs[0] != epochs[1]
    # the same batches for any number of workers (block_size a multiple of the batch size)
    ds.set_epoch(1)
    assert sorted(map(tuple, _loader_ids(ds, 4, 0))) == sorted(map(tuple, batches))


def test_order_is_seeded(data: Path) -> None:
    def order(seed: int, epoch: int) -> list[int]:
        ds = ShardDataset(data / "shards/train", seed=seed)
        ds.set_epoch(epoch)
        return _ids(ds)

    assert order(0, 2) == order(0, 2)
    assert order(0, 2) != order(0, 3) and order(0, 2) != order(1, 2)
    ordered = ShardDataset(data / "shards/train", shuffle=False)
    assert _ids(ordered) == list(_direct(data))  # shard order
    ordered.set_epoch(5)
    assert _ids(ordered) == list(_direct(data))


def test_ranks_and_workers_partition(data: Path) -> None:
    every = set(_direct(data))
    for world in (2, 5):  # 48 % 5 = 3 scenes dropped per epoch
        for epoch in (0, 1):
            per_rank = []
            for rank in range(world):
                ds = ShardDataset(data / "shards/train", rank=rank, world_size=world,
                                  block_size=4)
                ds.set_epoch(epoch)
                workers = 2 if world == 2 else 0
                batches = _loader_ids(ds, 4, workers)
                assert len(batches) == ds.num_batches(4, workers)
                per_rank.append(sum(batches, []))
            seen = sum(per_rank, [])
            assert {len(r) for r in per_rank} == {48 // world} == {ds.num_scenes()}
            assert len(seen) == len(set(seen)) == ds.num_scenes(per_rank=False)
            assert set(seen) <= every
    # evaluation: nothing dropped, shard order split into contiguous slices
    slices = [_ids(ShardDataset(data / "shards/train", shuffle=False, rank=r, world_size=5))
              for r in range(5)]
    assert sum(slices, []) == list(_direct(data))
    assert {len(s) for s in slices} == {9, 10}


def _selected(data: Path, selection: SceneSelection, split: str = "train", seed: int = 0,
              epoch: int = 0, world: int = 1) -> set[int]:
    labels = read_labels(data / "labels", split) if selection.needs_labels else None
    out: set[int] = set()
    for rank in range(world):
        ds = ShardDataset(data / "shards" / split, seed=seed, selection=selection, rank=rank,
                          world_size=world, drop_remainder=False, labels=labels)
        ds.set_epoch(epoch)
        out |= set(_ids(ds))
    assert len(out) == ds.num_scenes(per_rank=False)
    return out


def test_fraction_is_an_exact_subset_fixed_by_seq_id(data: Path) -> None:
    def subset(fraction: float, **kw: int) -> set[int]:
        return _selected(data, SceneSelection(fraction=fraction), **kw)

    half, quarter = subset(0.5), subset(0.25)
    assert (len(half), len(quarter)) == (24, 12)  # exactly round(f · 48)
    assert half == subset(0.5, epoch=1) == subset(0.5, world=3) == subset(0.5, seed=1)
    assert quarter <= half and subset(1.0) == set(_direct(data))
    train = ShardDataset.for_training(data / "shards/train", TrainParams(fraction=0.25, seed=9))
    assert set(_ids(train)) == quarter


def _labels(data: Path, split: str, column: str = "maneuver") -> dict[int, int]:
    t = read_labels(data / "labels", split)
    return dict(zip(t.column("seq_id").to_pylist(), t.column(column).to_pylist(), strict=True))


def test_new_city_keeps_one_city_and_an_exact_fraction_of_the_other(data: Path) -> None:
    city = {k: str(s["city"]) for k, s in _direct(data).items()}
    pit = {k for k, c in city.items() if c == "PIT"}
    assert 0 < len(pit) < len(city)
    got = _selected(data, SceneSelection(city="PIT", other_city_fraction=0.2))
    assert pit <= got and len(got - pit) == round(0.2 * (len(city) - len(pit)))
    train = ShardDataset.for_training(data / "shards/train",
                                      TrainParams(city="PIT", other_city_fraction=0.2))
    assert set(_ids(train)) == got
    val_city = {k: str(s["city"]) for k, s in _direct(data, "val").items()}
    val = ShardDataset.for_evaluation(data / "shards/val", EvaluateParams(city="MIA"))
    assert set(_ids(val)) == {k for k, c in val_city.items() if c == "MIA"}


@pytest.mark.parametrize("subset", ["difficult", "difficult_truth"])
def test_difficult_validation_is_turns_and_lane_changes(data: Path, subset: str) -> None:
    column = "truth" if subset == "difficult_truth" else "maneuver"
    labels = _labels(data, "val", column)
    want = {k for k, c in labels.items() if c in {int(m) for m in DIFFICULT}}
    assert 0 < len(want) < len(labels)
    val = ShardDataset.for_evaluation(data / "shards/val", EvaluateParams(subset=subset),
                                      labels=read_labels(data / "labels", "val"))
    assert set(_ids(val)) == want
    with pytest.raises(ConfigError, match="labels"):
        ShardDataset.for_evaluation(data / "shards/val", EvaluateParams(subset=subset))


def test_straight2x_makes_maintain_speed_twice_as_frequent(data: Path) -> None:
    labels = _labels(data, "train")
    got = _selected(data, SceneSelection(balance="straight2x"))
    straight = {k for k, c in labels.items() if c == 0}
    assert straight <= got and len(straight) >= 2
    for code in range(1, 6):
        have = {k for k, c in labels.items() if c == code}
        assert len(got & have) == min(len(have), len(straight) // 2), code
    assert all(labels[k] >= 0 for k in got)


def test_rotation_preserves_geometry_and_world_mapping(data: Path) -> None:
    direct = _direct(data)
    scene = direct[min(direct)]
    same = rotate_scene(scene, 0.0)
    for key in GEOMETRY:
        np.testing.assert_array_equal(same[key], scene[key])

    for rotation in ("random", "discrete12"):
        ds = ShardDataset(data / "shards/train", rotation=rotation)
        angles = []
        for rot in ds:
            s = direct[int(rot["seq_id"])]
            angle = float(rot["theta"]) - float(s["theta"])
            angles.append(angle)
            pts, pts_rot = (np.concatenate([x["ctrs"], x["node_ctrs"][::5]]) for x in (s, rot))
            d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
            d_rot = np.linalg.norm(pts_rot[:, None] - pts_rot[None], axis=-1)
            np.testing.assert_allclose(d_rot, d, atol=1e-3)
            np.testing.assert_array_equal(rot["feats"][..., 2], s["feats"][..., 2])
            np.testing.assert_allclose(np.linalg.norm(rot["feats"][..., :2], axis=-1),
                                       np.linalg.norm(s["feats"][..., :2], axis=-1), atol=1e-4)
            np.testing.assert_array_equal(rot["future_valid"], s["future_valid"])
            np.testing.assert_array_equal(rot["orig"], s["orig"])
            for key in ("future", "node_ctrs", "ctrs"):
                np.testing.assert_allclose(
                    scene_to_world(rot[key], rot["orig"], rot["theta"]),
                    scene_to_world(s[key], s["orig"], s["theta"]), atol=2e-3)
        steps = np.round(np.mod(angles, 2 * np.pi) / (np.pi / 6), 6)
        if rotation == "discrete12":
            assert np.all(steps == np.round(steps)) and len(set(steps)) > 3
        else:
            assert not np.all(steps == np.round(steps))
    ds.set_epoch(1)
    assert [float(s["theta"]) for s in ds] != [float(s["theta"]) for s in
                                               ShardDataset(data / "shards/train",
                                                            rotation="discrete12")]


def _positions(scene: dict) -> tuple[np.ndarray, np.ndarray]:
    """(A, 20, 2) observed positions rebuilt from ctrs and displacements, (A, 20) validity."""
    d = scene["feats"][..., :2].astype(np.float64)
    after = np.cumsum(d[:, ::-1], axis=1)[:, ::-1] - d  # Σ_{s>t} d_s
    return scene["ctrs"][:, None, :] - after, scene["feats"][..., 2] > 0


def test_noise(data: Path) -> None:
    val = data / "shards/val"
    clean = _direct(data, "val")
    params = EvaluateParams(noise_sigma=0.2, noise_prob=0.0)
    for s in ShardDataset.for_evaluation(val, params):
        for key in GEOMETRY:
            np.testing.assert_array_equal(s[key], clean[int(s["seq_id"])][key])

    agents = ShardDataset.for_evaluation(val, EvaluateParams(noise_sigma=0.2, noise_prob=1.0))
    diffs, steps = [], []
    for s in agents:
        c = clean[int(s["seq_id"])]
        (p, valid), (p0, valid0) = _positions(s), _positions(c)
        np.testing.assert_array_equal(valid, valid0)
        first = np.argmax(valid, axis=1)
        assert not s["feats"][np.arange(len(first)), first, :2].any()
        assert not s["feats"][~valid].any()
        diffs.append((p - p0)[valid])
        steps.append((p - p0)[:, 1:] - (p - p0)[:, :-1])  # independent per step: std √2 σ
        steps[-1] = steps[-1][valid[:, 1:] & valid[:, :-1]]
        np.testing.assert_array_equal(s["future"], c["future"])
        np.testing.assert_array_equal(s["node_ctrs"], c["node_ctrs"])
    diffs = np.concatenate(diffs)
    assert diffs.size > 1000 and abs(diffs.std() - 0.2) < 0.02 and abs(diffs.mean()) < 0.02
    assert abs(np.concatenate(steps).std() - 0.2 * np.sqrt(2)) < 0.03
    again = ShardDataset.for_evaluation(val, EvaluateParams(noise_sigma=0.2, noise_prob=1.0))
    assert all(np.array_equal(a["feats"], b["feats"]) for a, b in zip(agents, again, strict=True))

    lanes = ShardDataset(val, shuffle=False, seed=1, noise=Noise(0.2, "lanes", 0.5))
    moved, total, shift = 0, 0, []
    for s in lanes:
        c = clean[int(s["seq_id"])]
        np.testing.assert_array_equal(s["node_feats"], c["node_feats"])
        np.testing.assert_array_equal(s["feats"], c["feats"])
        delta = s["node_ctrs"] - c["node_ctrs"]
        hit = (delta != 0).any(axis=1)
        moved, total = moved + hit.sum(), total + hit.size
        shift.append(delta[hit])
    assert abs(moved / total - 0.5) < 0.05
    assert abs(np.concatenate(shift).std() - 0.2) < 0.02
    scene = clean[min(clean)]
    out = perturb_scene(scene, Noise(0.2, "lanes", 0.0), np.random.default_rng(0))
    for key in GEOMETRY:
        np.testing.assert_array_equal(out[key], scene[key])


def test_maneuver_join(data: Path) -> None:
    table = read_labels(data / "labels", "train")
    expected = dict(zip(table.column("seq_id").to_pylist(), table.column("maneuver").to_pylist(),
                        strict=True))
    ds = ShardDataset.for_training(data / "shards/train", TrainParams(), labels=table)
    got = {int(s["seq_id"]): s["maneuver"] for s in ds}
    assert got == expected and len(set(got.values())) > 1
    batch = next(iter(make_loader(ds, 8)))
    assert batch.maneuver is not None and batch.seq_id is not None
    assert batch.maneuver.tolist() == [expected[i] for i in batch.seq_id.tolist()]
    with pytest.raises(DataError, match="not in the maneuver labels"):
        ShardDataset(data / "shards/train", labels=read_labels(data / "labels", "val"))


@pytest.mark.parametrize("workers", [0, 2])
def test_loader_batches_equal_direct_collate(data: Path, workers: int) -> None:
    direct = _direct(data)
    ds = ShardDataset(data / "shards/train", seed=7, block_size=8)
    ds.set_epoch(4)
    for batch in make_loader(ds, 4, workers):
        assert batch.seq_id is not None
        assert_batches_equal(batch, collate([direct[i] for i in batch.seq_id.tolist()]))
    assert batch.node_d2i is not None and batch.node_d2i.dtype == torch.int64
    assert batch.orig is not None and batch.orig.dtype == np.float64
    assert batch.city is not None and set(batch.city) <= {"MIA", "PIT"}
    moved = batch.to("cpu", torch.float64)
    assert moved.city == batch.city and moved.orig is batch.orig
    assert moved.node_ctrs.dtype == torch.float64 and moved.node_d2i.dtype == torch.int64


def test_test_split_has_no_future(data: Path) -> None:
    ds = ShardDataset(data / "shards/test", shuffle=False)
    batch = next(iter(make_loader(ds, 6)))
    assert batch.num_scenes == 6 and batch.actor_future is None and batch.maneuver is None


def test_bad_options(data: Path) -> None:
    with pytest.raises(ConfigError):
        ShardDataset(data / "shards/train", rank=2, world_size=2)
    with pytest.raises(ConfigError, match="multiple of the batch size"):
        make_loader(ShardDataset(data / "shards/train", block_size=6), 4, num_workers=2)
    with pytest.raises(DataError, match="no part"):
        ShardDataset(data / "labels")


def test_new_city_among_argoverse2s_six_keeps_an_exact_fraction_of_the_others(
        tmp_path: Path) -> None:
    """AV2 city names select like v1's: one city in full, round(f · m) of the m others, nested."""
    rng = np.random.default_rng(3)
    cities = np.array(typing.get_args(CityName)[2:])[rng.integers(0, 6, 600)]
    seq_ids = rng.permutation(10_000)[:600].astype(np.int64)
    home = cities == "austin"
    picks = {}
    for f in (0.0, 0.2, 0.5):
        keep = SceneSelection(city="austin", other_city_fraction=f).keep(seq_ids, cities)
        assert np.array_equal(keep & home, home)
        assert int((keep & ~home).sum()) == round(f * int((~home).sum()))
        picks[f] = set(seq_ids[keep & ~home].tolist())
    assert picks[0.0] <= picks[0.2] <= picks[0.5]
    params = tmp_path / "params.yaml"
    params.write_text("train: {city: washington-dc}\nevaluate: {city: palo-alto}\n")
    loaded = load_params(params)
    assert (loaded.train.city, loaded.evaluate.city) == ("washington-dc", "palo-alto")
    params.write_text("train: {city: Austin}\n")
    with pytest.raises(ConfigError, match="city"):
        load_params(params)
