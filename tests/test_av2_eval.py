"""Argoverse 2 evaluation: the metrics at AV2 sizes against av2's own metric functions, the
submission file against av2's submission reader, and the real scenario end to end: validate →
preprocess → one training step → evaluate → submit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ssl_lanes.cli import main
from ssl_lanes.train.metrics import MISS_THRESHOLD, forecast_metrics, scenario_metrics
from ssl_lanes.train.submission import submission_table

av2_metrics = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission  # noqa: E402
from av2.datasets.motion_forecasting.scenario_serialization import (  # noqa: E402
    load_argoverse_scenario_parquet,
)
from test_argoverse2 import SCENARIO, SCENARIO_ID, make_root  # noqa: E402


def av2_scenario_metrics(pred: np.ndarray, prob: np.ndarray, gt: np.ndarray, k: int
                         ) -> dict[str, np.ndarray]:
    """The AV2 benchmark's per-scenario numbers from av2's functions: the mode with the smallest
    FDE among the first k, its ADE, FDE, miss (2 m) and brier-FDE (probabilities normalised over
    the k)."""
    out: dict[str, list[float]] = {"minADE": [], "minFDE": [], "MR": [], "brier_minFDE": []}
    for p, q, g in zip(pred[:, :k], prob[:, :k], gt, strict=True):
        fde = av2_metrics.compute_fde(p, g)
        best = int(np.argmin(fde))
        out["minFDE"].append(fde[best])
        out["minADE"].append(av2_metrics.compute_ade(p, g)[best])
        out["MR"].append(float(av2_metrics.compute_is_missed_prediction(p, g, 2.0)[best]))
        out["brier_minFDE"].append(av2_metrics.compute_brier_fde(p, g, q, normalize=True)[best])
    return {key: np.array(v) for key, v in out.items()}


def test_metrics_match_av2_at_av2_sizes() -> None:
    rng = np.random.default_rng(7)
    b, modes, t = 64, 6, 60
    gt = np.cumsum(rng.normal(0, 0.5, (b, t, 2)), axis=1)
    pred = gt[:, None] + rng.normal(0, 1.5, (b, modes, t, 2)) * rng.uniform(0, 2, (b, modes, 1, 1))
    scores = rng.normal(size=(b, modes))
    prob = np.exp(scores) / np.exp(scores).sum(1, keepdims=True)
    order = np.argsort(-prob, axis=1)  # modes sorted by descending probability, as models give
    pred = np.take_along_axis(pred, order[:, :, None, None], axis=1)
    prob = np.take_along_axis(prob, order, axis=1)
    assert MISS_THRESHOLD == 2.0
    for k in (1, 6):
        ours = scenario_metrics(pred, prob, gt, k)
        theirs = av2_scenario_metrics(pred, prob, gt, k)
        for name in theirs:
            np.testing.assert_allclose(ours[name], theirs[name], rtol=1e-12, atol=1e-12)
        assert 0 < ours["MR"].mean() < 1  # both hits and misses are exercised
    means = forecast_metrics(pred, prob, gt, (1, 6))
    assert means["brier_minFDE_1"] == pytest.approx(means["minFDE_1"])  # p = 1 for one mode
    assert means["minFDE_6"] <= means["minFDE_1"]


def test_submission_reads_back_with_av2(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    b, modes = 5, 6
    world = rng.normal(size=(b, modes, 60, 2)) * 50 + 3000
    prob = rng.dirichlet(np.ones(modes), size=b).astype(np.float32)
    prob = -np.sort(-prob, axis=1)
    ids = [f"scenario-{i}" for i in range(b)]
    tracks = [str(1000 + i) for i in range(b)]
    path = tmp_path / "submission.parquet"
    pq.write_table(submission_table(ids, tracks, world, prob), path)
    sub = ChallengeSubmission.from_parquet(path)
    assert sorted(sub.predictions) == ids
    for i, sid in enumerate(ids):
        probs, trajectories = sub.predictions[sid]
        assert list(trajectories) == [tracks[i]]
        np.testing.assert_allclose(probs, prob[i] / prob[i].astype(np.float64).sum(), rtol=1e-12)
        np.testing.assert_array_equal(trajectories[tracks[i]], world[i])


def test_submission_keeps_the_six_best_of_more_modes() -> None:
    world = np.arange(8 * 60 * 2, dtype=np.float64).reshape(1, 8, 60, 2)
    prob = np.array([[0.3, 0.2, 0.15, 0.1, 0.1, 0.05, 0.05, 0.05]])
    table = submission_table(["s"], ["t"], world, prob)
    assert table.num_rows == 6
    assert np.isclose(sum(table.column("probability").to_pylist()), 1.0)
    assert table.column("predicted_trajectory_x").to_pylist()[5] == world[0, 5, :, 0].tolist()


def test_real_scenario_end_to_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    make_root(tmp_path / "av2")
    monkeypatch.chdir(tmp_path)
    Path("params.yaml").write_text(
        "data:\n  root: av2\n"
        "preprocess:\n  out: shards\n  workers: 1\n"
        "model:\n  num_preds: 60\n"
        "train:\n  out: trainout\n  steps: 1\n  batch_size: 1\n  device: cpu\n"
        "  num_workers: 0\n"
        "evaluate:\n  out: evalout\n  figure_scenes: 1\n")
    assert main(["validate"]) == 0
    assert main(["preprocess"]) == 0
    for split in ("train", "val", "test"):
        meta = pq.ParquetFile(f"shards/{split}/part-00000.parquet").schema_arrow.metadata
        assert (meta[b"ssl_lanes.obs_steps"], meta[b"ssl_lanes.future_steps"]) == (b"50", b"60")
    # the v1 default horizon on AV2 shards is a one-line error before any training
    Path("p30.yaml").write_text(Path("params.yaml").read_text().replace("num_preds: 60",
                                                                        "num_preds: 30"))
    capsys.readouterr()
    assert main(["--params", "p30.yaml", "train", "--results", "res30"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("ssl-lanes train: error: model.num_preds is 30 but the shards in shards/train "
                   "hold 60 future steps (50 observed): set model.num_preds to 60")
    assert main(["train", "--results", "res"]) == 0
    assert main(["evaluate"]) == 0
    assert main(["submit", "--out", "submission.parquet"]) == 0
    capsys.readouterr()

    # the val forecasts are the focal track's, scored as av2 scores them
    metrics = json.loads(Path("evalout/metrics.json").read_text())
    assert metrics["num_scenes"] == 1 and metrics["param_count"] == 1_889_041
    fc = pq.read_table("evalout/forecasts.parquet").to_pylist()[0]
    modes = np.array(fc["modes"], dtype=np.float64).reshape(6, 60, 2)
    gt = np.array(fc["gt"], dtype=np.float64).reshape(60, 2)
    scenario = load_argoverse_scenario_parquet(SCENARIO)
    focal = next(t for t in scenario.tracks if t.track_id == scenario.focal_track_id)
    truth = np.array([s.position for s in focal.object_states if s.timestep >= 50])
    np.testing.assert_allclose(gt, truth, atol=1e-3)  # float32 world coordinates
    prob = np.array(fc["probabilities"], dtype=np.float64)
    for k in (1, 6):
        ref = av2_scenario_metrics(modes[None], prob[None], truth[None], k)
        for name, value in ref.items():
            assert metrics[f"{name}_{k}"] == pytest.approx(float(value[0]), abs=2e-3)

    # the test split's submission loads with av2's reader: the focal track, 6 modes × 60 steps
    sub = ChallengeSubmission.from_parquet(Path("submission.parquet"))
    probs, trajectories = sub.predictions[SCENARIO_ID]
    assert list(trajectories) == [scenario.focal_track_id]
    assert trajectories[scenario.focal_track_id].shape == (6, 60, 2)
    assert np.isclose(probs.sum(), 1.0)
    observed = np.array([s.position for s in focal.object_states if s.timestep == 49])[0]
    assert np.linalg.norm(trajectories[scenario.focal_track_id][:, 0] - observed, axis=1).max() \
        < 20.0  # the forecasts start where the focal agent is, in the world frame
