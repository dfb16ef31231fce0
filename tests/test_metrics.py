"""Argoverse metrics against brute-force loops, and the constant-velocity baseline."""

from __future__ import annotations

import numpy as np
import pytest

from ssl_lanes.train.metrics import constant_velocity, forecast_metrics, scenario_metrics


def _brute(pred: np.ndarray, prob: np.ndarray, gt: np.ndarray, k: int) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {"minADE": [], "minFDE": [], "MR": [], "brier_minFDE": []}
    for b in range(pred.shape[0]):
        best, best_fde = 0, float("inf")
        for j in range(k):
            fde = float(np.sqrt(((pred[b, j, -1] - gt[b, -1]) ** 2).sum()))
            if fde < best_fde:
                best, best_fde = j, fde
        ade = np.mean([np.sqrt(((pred[b, best, t] - gt[b, t]) ** 2).sum())
                       for t in range(gt.shape[1])])
        p = prob[b, best] / sum(prob[b, :k])
        out["minADE"].append(float(ade))
        out["minFDE"].append(best_fde)
        out["MR"].append(float(best_fde > 2.0))
        out["brier_minFDE"].append(best_fde + (1 - p) ** 2)
    return out


def test_metrics_match_brute_force_with_ties() -> None:
    rng = np.random.default_rng(0)
    b, k, t = 40, 6, 30
    gt = np.cumsum(rng.normal(0, 1, (b, t, 2)), 1)
    pred = gt[:, None] + rng.normal(0, 2, (b, k, t, 2))
    # exact FDE ties (dyadic endpoints, so the errors are bit-equal): mode 4 ends at mode 1's
    # endpoint mirrored about the gt endpoint (even scenes) or at the same point (odd scenes)
    gt[:, -1] = np.round(gt[:, -1] * 8) / 8
    d = np.round(rng.normal(0, 2, (b, 2)) * 8) / 8
    pred[:, 1, -1] = gt[:, -1] + d
    pred[:, 4, -1] = gt[:, -1] + np.where(np.arange(b)[:, None] % 2 == 0, -d, d)
    fde = np.linalg.norm(pred[:, :, -1] - gt[:, None, -1], axis=-1)
    assert (np.argmin(fde, 1) == 1).any()  # some ties decide the chosen mode
    scores = rng.normal(0, 1, (b, k))
    prob = np.exp(scores) / np.exp(scores).sum(1, keepdims=True)
    for kk in (1, 6):
        fast = scenario_metrics(pred, prob, gt, kk)
        for name, values in _brute(pred, prob, gt, kk).items():
            np.testing.assert_allclose(fast[name], values, rtol=1e-12, err_msg=name)
    summary = forecast_metrics(pred, prob, gt)
    assert set(summary) == {f"{m}_{kk}" for m in ("minADE", "minFDE", "MR", "brier_minFDE")
                            for kk in (1, 6)}
    assert summary["minFDE_6"] <= summary["minFDE_1"]
    # K = 1: the probability renormalised over one mode is 1, so brier = minFDE
    assert summary["brier_minFDE_1"] == pytest.approx(summary["minFDE_1"])


def test_tie_picks_earlier_mode() -> None:
    gt = np.zeros((1, 30, 2))
    pred = np.zeros((1, 2, 30, 2))
    pred[0, 0, :, 0] = 1.0  # ADE 1, FDE 1
    pred[0, 1, :-1, 0] = 3.0  # ADE ≈ 2.93, FDE 1 (same endpoint error)
    pred[0, 1, -1, 1] = -1.0
    out = scenario_metrics(pred, np.array([[0.25, 0.75]]), gt, 2)
    assert out["minADE"][0] == pytest.approx(1.0)
    assert out["brier_minFDE"][0] == pytest.approx(1.0 + 0.75**2)


def _track(speed: np.ndarray, first_valid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight constant-velocity history (layout: docs/format.md#actors) and its continuation."""
    steps = np.arange(50)[:, None]
    pos = np.array([3.0, -2.0]) + steps * speed
    feats = np.zeros((20, 3))
    feats[first_valid + 1:20, :2] = speed
    feats[first_valid:, 2] = 1.0
    return feats, pos[19], pos[20:]


def test_constant_velocity_straight_track_is_exact() -> None:
    tracks = [_track(np.array([1.5, 0.5]), 0), _track(np.array([-0.7, 2.0]), 12)]
    feats = np.stack([f for f, _, _ in tracks])
    ctrs = np.stack([c for _, c, _ in tracks])
    gt = np.stack([g for _, _, g in tracks])
    for window in (None, 1, 3):
        pred = constant_velocity(feats, ctrs, window=window)
        assert pred.shape == (2, 1, 30, 2)
        np.testing.assert_allclose(pred[:, 0], gt, atol=1e-12)
    metrics = forecast_metrics(pred, np.ones((2, 1)), gt, ks=(1,))
    assert metrics["minADE_1"] == pytest.approx(0.0, abs=1e-12)


def test_constant_velocity_averages_counted_displacements() -> None:
    feats = np.zeros((2, 20, 3))
    feats[0, 16:, 2] = 1.0  # valid steps 16–19: displacements at 17, 18, 19 count
    feats[0, 17:, :2] = [[1.0, 0.0], [2.0, 0.0], [3.0, 3.0]]
    feats[1, 19, 2] = 1.0  # one valid step: no displacement, zero velocity
    ctrs = np.zeros((2, 2))
    np.testing.assert_allclose(constant_velocity(feats, ctrs)[:, 0, 0], [[2.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(constant_velocity(feats, ctrs, window=2)[0, 0, 0], [2.5, 1.5])
