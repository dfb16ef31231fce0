"""Evaluate stage, exported model and forecasts file, figure: against hand-computed values."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torch import nn

from ssl_lanes.errors import DataError
from ssl_lanes.params import EvaluateParams, ModelParams, PreprocessParams
from ssl_lanes.pipeline.preprocess.scene import to_scene
from ssl_lanes.pipeline.preprocess.stage import preprocess_split
from ssl_lanes.testing import random_scene
from ssl_lanes.train.batch import collate
from ssl_lanes.train.evaluate import evaluate, run_evaluate
from ssl_lanes.train.figure import history_positions, plot_scenes
from ssl_lanes.train.metrics import constant_velocity, forecast_metrics, scenario_metrics
from ssl_lanes.train.model import SSLLanesNet
from ssl_lanes.train.predict import export_model, forecast, inference_param_count, load_model

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_scenes(n: int = 6, seed: int = 0) -> list[dict]:
    """Random shard-like scenes; every AGENT future is complete except scene 3's."""
    rng = np.random.default_rng(seed)
    scenes = []
    for i in range(n):
        s = random_scene(rng, num_lanes=6, num_actors=int(rng.integers(2, 5)), extent=40.0)
        s["future_valid"][0] = np.arange(30) < (17 if i == 3 else 30)
        s.update(seq_id=np.int64(1000 + 7 * i), city=["MIA", "PIT"][i % 2],
                 maneuver=[3, 0, 3, 5, -1, 0][i],
                 orig=np.array([2500.0, 1200.0]) + rng.uniform(-900.0, 900.0, 2),
                 theta=float(rng.uniform(-np.pi, np.pi)))
        scenes.append(s)
    return scenes


@pytest.fixture(scope="module")
def model() -> SSLLanesNet:
    torch.manual_seed(0)
    return SSLLanesNet().eval()


@pytest.fixture(scope="module")
def scenes() -> list[dict]:
    return make_scenes()


@pytest.fixture(scope="module")
def reference(model: SSLLanesNet, scenes: list[dict]) -> dict[str, np.ndarray]:
    """The model's AGENT outputs on all scenes in one batch, and the inputs metrics need."""
    batch = collate(scenes)
    with torch.no_grad():
        out = model(batch)
    agent = batch.agent_index
    return {"modes": out["reg"][agent].numpy(),
            "prob": torch.softmax(out["cls"][agent], 1).numpy(),
            "gt": batch.actor_future[agent].numpy(),
            "valid": batch.actor_future_valid[agent].numpy(),
            "feats": batch.actor_feats[agent].transpose(1, 2).numpy(),
            "ctrs": batch.actor_ctrs[agent].numpy()}


@pytest.fixture(scope="module")
def run(model: SSLLanesNet, scenes: list[dict], tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("eval")
    return evaluate(model, scenes, EvaluateParams(out=str(out), batch_size=4, figure_scenes=3))


def test_metrics_json_equals_forecast_metrics(run, reference: dict[str, np.ndarray]) -> None:
    metrics = json.loads(run.metrics_path.read_text())
    assert list(metrics) == sorted(metrics)
    assert metrics == run.metrics
    full = reference["valid"].all(1)
    assert full.sum() == 5  # scene 3's AGENT future is incomplete: not scored
    gt = reference["gt"][full].astype(np.float64)
    expected = forecast_metrics(reference["modes"][full].astype(np.float64),
                                reference["prob"][full].astype(np.float64), gt)
    cv = constant_velocity(reference["feats"][full].astype(np.float64),
                           reference["ctrs"][full].astype(np.float64))
    expected |= {f"cv_{k}": v for k, v in forecast_metrics(cv, np.ones((5, 1)), gt).items()}
    assert set(metrics) == set(expected) | {"param_count", "num_scenes", "num_scenes_excluded",
                                            "by_city", "by_maneuver"}
    per_scene = scenario_metrics(reference["modes"][full].astype(np.float64),
                                 reference["prob"][full].astype(np.float64), gt, 6)
    city = np.array(["MIA", "PIT"] * 3)[full]
    label = np.array([3, 0, 3, 5, -1, 0])[full]  # scene 3 (lane change) is not scored
    groups = {"by_city": {"MIA": city == "MIA", "PIT": city == "PIT"},
              "by_maneuver": {"maintain_speed": label == 0, "turn_left": label == 3}}
    for key, want in groups.items():
        assert set(metrics[key]) == set(want)
        for name, sel in want.items():
            got = metrics[key][name]
            assert got["num_scenes"] == int(sel.sum())
            for m in ("minADE", "minFDE", "MR"):
                assert got[f"{m}_6"] == pytest.approx(per_scene[m][sel].mean(), rel=1e-5), m
    for key, value in expected.items():
        assert metrics[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    assert metrics["cv_minFDE_6"] == metrics["cv_minFDE_1"]
    assert metrics["param_count"] == 1_842_601
    assert (metrics["num_scenes"], metrics["num_scenes_excluded"]) == (5, 1)


def test_forecasts_parquet_round_trip(run, scenes: list[dict],
                                      reference: dict[str, np.ndarray]) -> None:
    table = pq.read_table(run.forecasts_path)
    assert table.schema.metadata[b"ssl_lanes.frame"] == b"world"
    rows = table.to_pydict()
    assert rows["seq_id"] == [int(s["seq_id"]) for s in scenes]
    assert rows["city"] == [s["city"] for s in scenes]
    np.testing.assert_array_equal(rows["orig"], [s["orig"] for s in scenes])
    np.testing.assert_array_equal(rows["theta"], [s["theta"] for s in scenes])
    prob = np.array(rows["probabilities"])
    np.testing.assert_allclose(prob.sum(1), 1.0, atol=1e-6)
    assert (np.diff(prob, axis=1) <= 0).all()
    np.testing.assert_allclose(prob, reference["prob"], atol=1e-6)
    valid = np.array(rows["gt_valid"])
    np.testing.assert_array_equal(valid, reference["valid"])
    for i, s in enumerate(scenes):
        world = np.array(rows["modes"][i], np.float64).reshape(6, 30, 2)
        back = to_scene(world, s["orig"], s["theta"])  # float32 city coordinates: < 1 mm
        np.testing.assert_allclose(back, reference["modes"][i], atol=1e-3)
        gt = np.array(rows["gt"][i], np.float64).reshape(30, 2)
        assert np.isnan(gt[~valid[i]]).all()
        np.testing.assert_allclose(to_scene(gt[valid[i]], s["orig"], s["theta"]),
                                   reference["gt"][i][valid[i]], atol=1e-3)


def test_outputs_are_byte_identical_for_dicts_batches_and_reruns(
        model: SSLLanesNet, scenes: list[dict], run, tmp_path: Path) -> None:
    params = EvaluateParams(out=str(tmp_path / "dicts"), batch_size=4, figure_scenes=3)
    again = evaluate(model, scenes, params)
    batches = [collate(scenes[:4]), collate(scenes[4:])]  # what a val loader yields
    params = EvaluateParams(out=str(tmp_path / "batches"), batch_size=4, figure_scenes=3)
    loader = evaluate(model, batches, params)
    for other in (again, loader):
        assert other.forecasts_path.read_bytes() == run.forecasts_path.read_bytes()
        assert other.metrics_path.read_bytes() == run.metrics_path.read_bytes()
        assert other.figure_path.read_bytes() == run.figure_path.read_bytes()


def test_export_load_round_trip_leaves_pretext_heads_behind(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = SSLLanesNet()
    model.pretext_heads["dummy"] = nn.Linear(128, 3)
    path = export_model(model, tmp_path / "sub" / "model.pt")
    payload = torch.load(path, weights_only=True)
    assert payload["format"] == "ssl-lanes-model" and payload["version"] == 1
    assert payload["param_count"] == 1_842_601
    assert not any(k.startswith("pretext_heads") for k in payload["state_dict"])
    assert not list(tmp_path.glob("sub/.*"))  # no temporary left behind
    loaded = load_model(path)
    assert inference_param_count(loaded) == 1_842_601 and not loaded.training
    batch = collate(make_scenes(3, seed=5))
    model.eval()
    with torch.no_grad():
        a, b = model(batch), loaded(batch)
    assert torch.equal(a["reg"], b["reg"]) and torch.equal(a["cls"], b["cls"])

    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(DataError, match="bad.pt"):
        load_model(tmp_path / "bad.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(DataError, match="not an exported"):
        load_model(tmp_path / "other.pt")
    assert "num_scales" not in payload["model_config"]  # the shards' NUM_SCALES, not a param
    # a file written while model.num_scales was a param (always 6) still loads; other counts
    # and unknown keys are one error naming the file
    for extra, error in (({"num_scales": 6}, None), ({"num_scales": 4}, "4 dilation scales"),
                         ({"n_lanes": 3}, "unexpected model_config")):
        old = dict(payload, model_config={**payload["model_config"], **extra})
        torch.save(old, tmp_path / "old.pt")
        if error is None:
            assert inference_param_count(load_model(tmp_path / "old.pt")) == 1_842_601
        else:
            with pytest.raises(DataError, match=f"old.pt.*{error}"):
                load_model(tmp_path / "old.pt")


def test_forecast_world_frame_and_inputs(model: SSLLanesNet, scenes: list[dict],
                                         reference: dict[str, np.ndarray]) -> None:
    model.train()
    fc = forecast(model, scenes)
    assert model.training  # mode restored
    assert fc.modes.shape == (6, 6, 30, 2) and fc.probabilities.dtype == np.float32
    np.testing.assert_allclose(fc.modes, reference["modes"], atol=1e-5)
    for i, s in enumerate(scenes):
        np.testing.assert_allclose(to_scene(fc.modes_world[i], s["orig"], s["theta"]),
                                   fc.modes[i], atol=1e-9)
    same = forecast(model.eval(), collate(scenes))
    np.testing.assert_array_equal(same.modes_world, fc.modes_world)
    bare = [{k: v for k, v in s.items() if k not in ("seq_id", "orig", "theta", "city")}
            for s in scenes]
    with pytest.raises(ValueError, match="seq_id"):
        forecast(model, bare)


def test_figure_is_a_png(run, scenes: list[dict], model: SSLLanesNet, tmp_path: Path) -> None:
    data = run.figure_path.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 20_000
    path = plot_scenes(scenes, forecast(model, scenes), tmp_path / "one.png", n=1)
    assert path.read_bytes().startswith(PNG_MAGIC)


def test_history_positions_invert_displacements() -> None:
    pos = np.cumsum(np.random.default_rng(0).normal(0, 1, (1, 20, 2)), 1)
    feats = np.zeros((1, 20, 3))
    feats[0, 5:, 2] = 1.0
    feats[0, 6:, :2] = np.diff(pos[0, 5:], axis=0)
    back = history_positions(feats, pos[:, -1])
    assert np.isnan(back[0, :5]).all()
    np.testing.assert_allclose(back[0, 5:], pos[0, 5:], atol=1e-12)


def test_run_evaluate_on_preprocessed_shards(dataset_root: Path, tmp_path: Path) -> None:
    shards = tmp_path / "shards"
    for split in ("val", "test"):
        preprocess_split(dataset_root, split, PreprocessParams(out=str(shards)), workers=1,
                         progress=False)
    torch.manual_seed(0)
    model_path = export_model(SSLLanesNet(), tmp_path / "model.pt")
    result = run_evaluate(model_path, shards / "val",
                          EvaluateParams(out=str(tmp_path / "out"), figure_scenes=1))
    assert result.metrics["num_scenes"] == 1 and result.metrics["param_count"] == 1_842_601
    assert pq.read_table(result.forecasts_path).column("seq_id").to_pylist() == [7]
    assert result.figure_path.read_bytes().startswith(PNG_MAGIC)
    with pytest.raises(DataError, match="futures"):
        run_evaluate(model_path, shards / "test", EvaluateParams(out=str(tmp_path / "test")))


def test_model_sizes_come_from_its_config(scenes: list[dict], tmp_path: Path) -> None:
    """3 modes: K = 1 and 3, a (3, 30, 2) forecasts column; a horizon unlike the data's is a
    one-line error, not a shape crash."""
    torch.manual_seed(0)
    small = SSLLanesNet(ModelParams(num_mods=3)).eval()
    result = evaluate(small, scenes, EvaluateParams(out=str(tmp_path / "m3"), batch_size=4,
                                                    figure_scenes=1))
    assert {"minFDE_1", "minFDE_3", "MR_3", "cv_minFDE_3"} <= set(result.metrics)
    assert not any(k.endswith("_6") for k in result.metrics)
    assert set(result.metrics["by_city"]["MIA"]) == {"minADE_3", "minFDE_3", "MR_3", "num_scenes"}
    table = pq.read_table(result.forecasts_path)
    assert table.schema.field("modes").type.list_size == 3 * 30 * 2
    assert table.schema.field("probabilities").type.list_size == 3
    long = SSLLanesNet(ModelParams(num_preds=60)).eval()
    with pytest.raises(ValueError, match="60"):
        evaluate(long, scenes, EvaluateParams(out=str(tmp_path / "h60"), batch_size=4))
    assert not (tmp_path / "h60" / "forecasts.parquet").exists()


def test_figure_write_is_atomic_and_deterministic(scenes: list[dict], model: SSLLanesNet,
                                                   tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """Same inputs → same bytes; a failing draw leaves the previous figure and no temp file."""
    fc = forecast(model, scenes)
    path = plot_scenes(scenes, fc, tmp_path / "fig.png", n=2)
    first = path.read_bytes()
    assert plot_scenes(scenes, fc, path, n=2).read_bytes() == first

    def broken(self: object, fname: object, **kwargs: object) -> None:
        fname.write(b"half a png")  # type: ignore[attr-defined]
        raise RuntimeError("disk full")

    monkeypatch.setattr("matplotlib.figure.Figure.savefig", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        plot_scenes(scenes, fc, path, n=2)
    assert path.read_bytes() == first and sorted(p.name for p in tmp_path.iterdir()) == ["fig.png"]
