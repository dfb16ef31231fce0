"""The pretrain stage and the final recipe's map-encoder initialisation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.params import (
    MaskParams,
    ModelParams,
    Params,
    PretrainParams,
    TrainParams,
)
from ssl_lanes.testing import synthetic_shards
from ssl_lanes.train import trainer
from ssl_lanes.train.model import SSLLanesNet
from ssl_lanes.train.predict import export_model, read_model_file
from ssl_lanes.train.pretrain import pretrain_params, run_pretraining
from ssl_lanes.train.trainer import fingerprint, init_map_encoder, run_training


def test_pretrain_params_depend_on_their_own_section_only() -> None:
    base = Params(pretrain=PretrainParams(steps=50, seed=3, mask=MaskParams(ratio=0.3)))
    p = pretrain_params(base)
    assert p.pretext_tasks == ("mask",) and p.mask.ratio == 0.3
    assert (p.train.steps, p.train.seed, p.train.out) == (50, 3, "data/pretrain")
    unrelated = Params(pretrain=base.pretrain, pretext="d2i", mask=MaskParams(ratio=0.5),
                       train=TrainParams(lr=0.5, steps=7, seed=9, init_map="pretrain"))
    assert pretrain_params(unrelated) == p
    assert pretrain_params(Params(pretrain=PretrainParams(steps=51))) != p


def _trained(path: Path, seed: int, steps: int | None = 5) -> SSLLanesNet:
    torch.manual_seed(seed)
    model = SSLLanesNet()
    export_model(model, path, trained_steps=steps)
    return model


def test_init_map_encoder_copies_the_map_encoder_only(tmp_path: Path) -> None:
    source = _trained(tmp_path / "mask.pt", seed=1)
    torch.manual_seed(2)
    model = SSLLanesNet()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    init_map_encoder(model, tmp_path / "mask.pt")
    for name, value in model.state_dict().items():
        if name.startswith("map_net."):
            assert torch.equal(value, source.state_dict()[name]), name
        else:
            assert torch.equal(value, before[name]), name
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items()
               if k.startswith("map_net."))


def test_init_map_encoder_refuses_placeholders_and_misfits(tmp_path: Path) -> None:
    _trained(tmp_path / "zero.pt", seed=1, steps=0)
    with pytest.raises(ConfigError, match="pretrain.steps"):
        init_map_encoder(SSLLanesNet(), tmp_path / "zero.pt")
    export_model(SSLLanesNet(ModelParams(n_map=64)), tmp_path / "small.pt", trained_steps=3)
    with pytest.raises(DataError, match="does not fit"):
        init_map_encoder(SSLLanesNet(), tmp_path / "small.pt")
    with pytest.raises(ConfigError):
        init_map_encoder(SSLLanesNet(), None)


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("pretrain")
    return synthetic_shards(base / "root", base / "shards", seed=2,
                            counts={"train": 16, "val": 4, "test": 2})


@pytest.mark.slow  # pretraining then training: ~26 s on 2 cores
def test_placeholder_then_recipe_from_a_trained_encoder(shards: Path, tmp_path: Path) -> None:
    train = TrainParams(out=str(tmp_path / "train"), steps=2, batch_size=4, num_workers=0,
                        init_map="pretrain", rotation="discrete12")
    placeholder = Params(pretrain=PretrainParams(out=str(tmp_path / "pre0"), steps=0),
                         train=train)
    path = run_pretraining(placeholder, shards, results_dir=tmp_path / "r0")
    assert read_model_file(path)["trained_steps"] == 0
    with pytest.raises(ConfigError, match="pretrain.steps"):
        run_training(placeholder, shards, None, results_dir=tmp_path / "t0", progress=False,
                     init_map_from=path)

    params = Params(pretrain=PretrainParams(out=str(tmp_path / "pre"), steps=2, batch_size=4),
                    train=train)
    path = run_pretraining(params, shards, results_dir=tmp_path / "r1")
    assert read_model_file(path)["trained_steps"] == 2
    key = fingerprint(params, shards, None, path)
    assert key != fingerprint(params, shards, None, tmp_path / "pre0" / "model.pt")
    summary = run_training(params, shards, None, results_dir=tmp_path / "t1", progress=False,
                           init_map_from=path)
    assert summary.steps == 2 and read_model_file(summary.model_path)["trained_steps"] == 2


def _city_ids(shards: Path) -> tuple[np.ndarray, np.ndarray]:
    table = pa.concat_tables(pq.read_table(p, columns=["seq_id", "city"])
                             for p in sorted((shards / "train").glob("part-*.parquet")))
    return table.column("seq_id").to_numpy(), np.asarray(table.column("city").to_pylist())


@pytest.mark.parametrize("selection", [{"fraction": 0.25},
                                       {"city": "PIT", "other_city_fraction": 0.2}],
                         ids=["fraction-0.25", "new-city-PIT"])
def test_pretraining_reads_the_scenes_training_reads(shards: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     selection: dict) -> None:
    """One epoch of batch-1 steps of pretraining and of training each: the seq ids they step on
    are the same set, and that set is the selection computed here from the shards alone
    (round(0.25 n) of the split; every PIT scene + round(0.2 m) of the m MIA scenes)."""
    ids, cities = _city_ids(shards)
    if "fraction" in selection:
        expected_count = round(0.25 * ids.size)
    else:
        pit = set(ids[cities == "PIT"].tolist())
        expected_count = len(pit) + round(0.2 * int((cities != "PIT").sum()))
    seen: dict[str, list[int]] = {"pretrain": [], "train": []}
    current: list[str] = []
    original = trainer.train_step_losses

    def recording(model, task, batch, *args, **kwargs):
        seen[current[0]].extend(batch.seq_id.tolist())
        return original(model, task, batch, *args, **kwargs)

    monkeypatch.setattr(trainer, "train_step_losses", recording)
    train = TrainParams(out=str(tmp_path / "train"), steps=expected_count, batch_size=1,
                        num_workers=0, seed=5, **selection)
    params = Params(pretrain=PretrainParams(out=str(tmp_path / "pre"), steps=expected_count,
                                            batch_size=1), train=train)
    assert pretrain_params(params).train.seed == 5  # follows the row's seed
    current[:] = ["pretrain"]
    run_pretraining(params, shards, results_dir=tmp_path / "r")
    current[:] = ["train"]
    run_training(params, shards, None, results_dir=tmp_path / "t", progress=False)
    assert len(seen["pretrain"]) == len(set(seen["pretrain"])) == expected_count
    assert set(seen["pretrain"]) == set(seen["train"])
    if "city" in selection:
        assert pit <= set(seen["train"])
        assert set(seen["train"]) < set(ids.tolist())


def test_pretraining_seed_follows_train_seed_unless_pinned() -> None:
    for seed in (0, 3):
        assert pretrain_params(Params(train=TrainParams(seed=seed))).train.seed == seed
    pinned = Params(pretrain=PretrainParams(seed=7), train=TrainParams(seed=3))
    assert pretrain_params(pinned).train.seed == 7
