"""Prediction loss and focal loss against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from ssl_lanes.train.losses import LossParams, focal_loss, prediction_loss

T = 4
GT = torch.stack([torch.arange(1.0, T + 1), torch.zeros(T)], -1)  # (T, 2): x = 1 … 4


def _offset(dx: float, dy: float) -> torch.Tensor:
    return GT + torch.tensor([dx, dy])


def _example() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Four actors, three modes, four steps (terminal threshold set to index 2 below).

    actor 0: endpoint errors (1.5, 0.5, 0.6); best = 1 (score 0.9). Mode 0 is 1.0 m worse with a
             score 0.1 above the best: violates, adds 0.2 − (0.9 − 1.0) = 0.3. Mode 2 is only
             0.1 m worse: ignored.
    actor 1: valid steps 0–1 only; errors at step 1 (3.0, 2.5, 4.0): best error 2.5 ≥ 2 m, so no
             score loss; regression on mode 1 over 2 steps; last index 1 < 2, no terminal term.
    actor 2: no valid future step: ignored (its values are garbage).
    actor 3: mode 0 exact; mode 1 5 m off with score 0.5 below (margin met); mode 2 5 m off with
             score 0.1 below: adds 0.2 − 0.1 = 0.1.
    """
    reg = torch.stack([
        torch.stack([_offset(0, 1.5), _offset(0, 0.5), _offset(0, 0.6)]),
        torch.stack([_offset(3, 0), _offset(0, 2.5), _offset(4, 0)]),
        torch.full((3, T, 2), 1e6),
        torch.stack([_offset(0, 0), _offset(5, 0), _offset(0, -5)]),
    ])
    cls = torch.tensor([[1.0, 0.9, 2.0], [0.0, 0.0, 0.0], [5.0, 4.0, 3.0], [1.0, 0.5, 0.9]])
    future = GT.expand(4, T, 2).clone()
    valid = torch.ones(4, T, dtype=torch.bool)
    valid[1, 2:] = False
    valid[2] = False
    return reg, cls.requires_grad_(), future, valid


def test_prediction_loss_by_hand() -> None:
    reg, cls, future, valid = _example()
    out = prediction_loss(reg, cls, future, valid, LossParams(terminal_min_last=2))
    # score: (0.3 + 0.1) / 2 violating pairs
    assert out["num_cls"].item() == 2
    assert out["cls"].item() == pytest.approx(0.2)
    # regression, smooth-L1 summed over x, y: actor 0: 4 steps × 0.5·0.5² = 0.5; actor 1: 2 steps
    # × (2.5 − 0.5) = 4.0; actor 3: 0. Over 4 + 2 + 4 valid steps.
    assert out["num_reg"].item() == 10
    assert out["reg"].item() == pytest.approx(4.5 / 10)
    # terminal: actors 0 and 3 (last index 3 ≥ 2): (0.125 + 0) / 2
    assert out["num_terminal"].item() == 2
    assert out["terminal"].item() == pytest.approx(0.0625)
    assert out["total"].item() == pytest.approx(0.2 + 0.45 + 0.0625)
    weighted = prediction_loss(reg, cls, future, valid, LossParams(
        terminal_min_last=2, cls_weight=2.0, reg_weight=0.5, terminal_weight=3.0))
    assert weighted["total"].item() == pytest.approx(0.4 + 0.225 + 0.1875)
    # d cls / d scores: each violating pair contributes (s_j − s_best) / 2
    out["cls"].backward()
    expected = torch.zeros(4, 3)
    expected[0, 0], expected[0, 1] = 0.5, -0.5
    expected[3, 2], expected[3, 0] = 0.5, -0.5
    torch.testing.assert_close(cls.grad, expected)


def test_terminal_threshold_default_and_ties() -> None:
    reg, cls, future, valid = _example()
    assert prediction_loss(reg, cls, future, valid)["num_terminal"].item() == 0  # last index < 16
    # equal endpoint errors: the earlier mode is the best one (its regression error is 1 m/step)
    tie = torch.stack([_offset(0, 1), _offset(0, 3)]).unsqueeze(0)
    tie[0, 1, -1] = _offset(0, -1)[-1]
    out = prediction_loss(tie, torch.zeros(1, 2), GT[None], torch.ones(1, T, dtype=torch.bool))
    assert out["reg"].item() == pytest.approx(0.5)


def test_no_valid_future_gives_zero_losses() -> None:
    reg, cls, future, valid = _example()
    out = prediction_loss(reg, cls, future, torch.zeros_like(valid))
    assert out["total"].item() == 0.0
    out["total"].backward()


def test_focal_loss_by_hand() -> None:
    logits = torch.tensor([0.0, math.log(3.0), -math.log(3.0), 2.0])  # p = .5, .75, .25, σ(2)
    target = torch.tensor([1.0, 0.0, 0.5, 1.0])
    p4 = 1 / (1 + math.exp(-2.0))
    pos = -(0.5**2) * math.log(0.5) - (1 - p4) ** 2 * math.log(p4)
    neg = -(1.0**4) * 0.75**2 * math.log(0.25) - (0.5**4) * 0.25**2 * math.log(0.75)
    assert focal_loss(logits, target).item() == pytest.approx((pos + neg) / 2)
    # no positive: the plain sum of the negative terms; a negative is never pushed up
    assert focal_loss(logits[1:3], target[1:3]).item() == pytest.approx(neg)
    x = torch.tensor([0.3], requires_grad=True)
    focal_loss(x, torch.tensor([0.0])).backward()
    assert x.grad is not None and x.grad.item() > 0
    # penalty reduction: a soft target near 1 costs less than a hard negative
    soft = focal_loss(torch.tensor([1.0]), torch.tensor([0.9]))
    hard = focal_loss(torch.tensor([1.0]), torch.tensor([0.0]))
    assert soft.item() == pytest.approx(0.1**4 * hard.item())


def test_actor_seen_at_future_step_zero_only_is_left_out() -> None:
    """An actor whose only valid future step is step 0 adds nothing (the reference's rule);
    `min_last_step=0` keeps it: one more valid step, its error in the regression term."""
    reg, cls, future, valid = _example()
    reg[2] = _offset(0, 3.0).expand(3, T, 2)  # 3 m off: smooth-L1 2.5 at its one valid step
    valid[2, 0] = True
    base = prediction_loss(reg, cls, future, valid, LossParams(terminal_min_last=2))
    assert base["num_reg"].item() == 10 and base["reg"].item() == pytest.approx(4.5 / 10)
    kept = prediction_loss(reg, cls, future, valid, LossParams(terminal_min_last=2,
                                                               min_last_step=0))
    assert kept["num_reg"].item() == 11 and kept["reg"].item() == pytest.approx(7.0 / 11)
