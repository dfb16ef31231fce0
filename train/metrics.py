"""Argoverse v1 AGENT forecasting metrics (docs/method.md#metrics) and a constant-velocity baseline.

numpy only; predictions come sorted by descending score, so "top K" is the first K modes.
"""

from __future__ import annotations

import numpy as np

MISS_THRESHOLD = 2.0


def scenario_metrics(pred: np.ndarray, prob: np.ndarray, gt: np.ndarray, k: int,
                     miss_th: float = MISS_THRESHOLD) -> dict[str, np.ndarray]:
    """Per-scenario minADE, minFDE, miss (0/1) and brier-minFDE over the first `k` modes.

    pred (B, K, T, 2), prob (B, K) mode probabilities (softmax of the scores), gt (B, T, 2). The
    chosen mode has the smallest final error (ties: the earlier mode); minADE is *its* mean error;
    brier-minFDE = minFDE + (1 − p)² with p its probability renormalised over the first k modes.
    """
    err = np.linalg.norm(pred[:, :k] - gt[:, None], axis=-1)  # (B, k, T)
    chosen = np.argmin(err[:, :, -1], axis=1)  # argmin returns the first of equal minima
    rows = np.arange(pred.shape[0])
    fde = err[rows, chosen, -1]
    top = prob[:, :k]
    p = top[rows, chosen] / top.sum(1)
    return {
        "minADE": err[rows, chosen].mean(-1),
        "minFDE": fde,
        "MR": (fde > miss_th).astype(np.float64),
        "brier_minFDE": fde + (1.0 - p) ** 2,
    }


def forecast_metrics(pred: np.ndarray, prob: np.ndarray, gt: np.ndarray,
                     ks: tuple[int, ...] = (1, 6),
                     miss_th: float = MISS_THRESHOLD) -> dict[str, float]:
    """Scenario averages of `scenario_metrics` for each K, keyed e.g. `minFDE_6`, `MR_1`."""
    out: dict[str, float] = {}
    for k in ks:
        for name, values in scenario_metrics(pred, prob, gt, k, miss_th).items():
            out[f"{name}_{k}"] = float(values.mean())
    return out


def constant_velocity(feats: np.ndarray, ctrs: np.ndarray, horizon: int = 30,
                      window: int | None = None) -> np.ndarray:
    """One-mode constant-velocity forecast from the observed history.

    feats (B, 20, 3): dx, dy, validity per step (docs/format.md#actors); ctrs (B, 2): position
    at the last observed step. A displacement counts when its step and the step before are both
    valid (the first valid step's zero displacement is excluded). Velocity = mean of the counted
    displacements among the last `window` steps (None: all steps — the Argoverse paper's baseline
    averages the whole observed track); 0 when none counts. Returns (B, 1, horizon, 2):
    ctrs + v·t for t = 1 … horizon.
    """
    valid = feats[:, :, 2] > 0
    counted = valid[:, 1:] & valid[:, :-1]  # steps 1 … 19
    disp = feats[:, 1:, :2]
    if window is not None:
        counted = counted & (np.arange(1, feats.shape[1]) >= feats.shape[1] - window)
    n = counted.sum(1, keepdims=True)
    vel = (disp * counted[..., None]).sum(1) / np.maximum(n, 1)
    steps = np.arange(1, horizon + 1)[:, None]
    return (ctrs[:, None, :] + steps * vel[:, None, :])[:, None]
