"""Training losses (docs/method.md#losses): LaneGCN prediction loss + terminal term, focal loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ssl_lanes.params import LossParams


def prediction_loss(reg: Tensor, cls: Tensor, future: Tensor, future_valid: Tensor,
                    config: LossParams | None = None) -> dict[str, Tensor]:
    """Max-margin score loss + smooth-L1 regression of the best mode + terminal smooth-L1.

    reg (A, M, T, 2), cls (A, M), future (A, T, 2), future_valid (A, T) bool; actors whose last
    valid future step index is below `min_last_step` (1: seen at future step 0 only, or never) are
    ignored, as in the reference. The best mode has the smallest error at the actor's last valid
    step (ties: the earlier mode). Returns `cls`, `reg`, `terminal`, `total` (weighted sum) and the
    normalisers `num_cls` (violating pairs), `num_reg` (valid steps), `num_terminal` (actors).
    Smooth-L1 (β = 1) is summed over x and y.
    """
    cfg = config or LossParams()
    steps = torch.arange(future.shape[1], device=future.device)
    last = torch.where(future_valid, steps, -1).amax(1)
    keep = last >= max(cfg.min_last_step, 0)
    reg, cls, future, future_valid, last = (
        reg[keep], cls[keep], future[keep], future_valid[keep], last[keep])
    rows = torch.arange(reg.shape[0], device=reg.device)

    end_err = torch.linalg.vector_norm(reg[rows, :, last] - future[rows, last].unsqueeze(1), dim=-1)
    min_err, best = end_err.min(1)
    margin = cls[rows, best].unsqueeze(1) - cls
    pushed = (min_err < cfg.cls_th).unsqueeze(1) & (end_err - min_err.unsqueeze(1) > cfg.cls_ignore)
    violating = pushed & (margin < cfg.mgn)
    num_cls = violating.sum()
    cls_loss = torch.where(violating, cfg.mgn - margin, 0.0).sum() / num_cls.clamp(min=1)

    best_reg = reg[rows, best]  # (A', T, 2)
    step_loss = F.smooth_l1_loss(best_reg, future, reduction="none").sum(-1)
    num_reg = future_valid.sum()
    reg_loss = torch.where(future_valid, step_loss, 0.0).sum() / num_reg.clamp(min=1)

    terminal = last >= cfg.terminal_min_last
    num_terminal = terminal.sum()
    term_loss = torch.where(terminal, step_loss[rows, last], 0.0).sum() / num_terminal.clamp(min=1)

    total = (cfg.cls_weight * cls_loss + cfg.reg_weight * reg_loss
             + cfg.terminal_weight * term_loss)
    return {"cls": cls_loss, "reg": reg_loss, "terminal": term_loss, "total": total,
            "num_cls": num_cls, "num_reg": num_reg, "num_terminal": num_terminal}


def focal_loss(logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss on p = sigmoid(logits), normalised by #positives.

    Positives (target == 1): −(1 − p)^α log p. Others, with soft target y ∈ [0, 1):
    −(1 − y)^β p^α log(1 − p) (for hard 0/1 targets (1 − y)^β = 1). With no positive the sum of
    the negative terms is returned.
    """
    pos = target == 1
    p = torch.sigmoid(logits)
    pos_term = -(1 - p).pow(alpha) * F.logsigmoid(logits)
    neg_term = -(1 - target).pow(beta) * p.pow(alpha) * F.logsigmoid(-logits)
    total = torch.where(pos, pos_term, neg_term).sum()
    return total / pos.sum().clamp(min=1)
