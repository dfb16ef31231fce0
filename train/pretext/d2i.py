"""Distance to intersection (docs/labels.md): per lane node, from its MapNet feature, the lane hop
count to the nearest intersection lane (`batch.node_d2i`, −1 = unreachable)."""

from __future__ import annotations

import numpy as np
import torch.nn.functional as F
from torch import Tensor

from ssl_lanes.params import D2ILoss, HeadKind, ModelParams, Params

from ..batch import SceneBatch
from .base import PretextTask, decoder, masked_mean, upcast


def d2i_regression_target(d2i: Tensor, max_hops: int) -> Tensor:
    """1/d for 1 ≤ d ≤ max_hops, 0 beyond (and 0 where d < 1, which the loss leaves out)."""
    d = d2i.double()
    return (d >= 1) * (d <= max_hops) / d.clamp(min=1)


def d2i_class(d2i: Tensor, max_hops: int) -> Tensor:
    """Bins d = 1, …, max_hops − 1 and d ≥ max_hops → classes 0 … max_hops − 1 (d ≥ 1 only).

    max_hops = 5 gives the paper's bins 1, 2, 3, 4, ≥ 5.
    """
    return d2i.clamp(1, max_hops) - 1


class DistanceToIntersection(PretextTask):
    """Regress 1/d (MSE) or classify the d bins (cross-entropy) of reachable non-intersection
    nodes (d ≥ 1); intersection (d = 0) and unreachable (d = −1) nodes are not supervised."""

    name = "d2i"

    def __init__(self, n_map: int, loss: D2ILoss = "regression", max_hops: int = 5,
                 head: HeadKind = "linear") -> None:
        super().__init__()
        self.kind, self.max_hops = loss, max_hops
        self.head = decoder(n_map, 1 if loss == "regression" else max_hops, head)

    @classmethod
    def from_params(cls, params: Params, model_config: ModelParams,
                    class_counts: np.ndarray | None = None) -> DistanceToIntersection:
        p = params.d2i
        return cls(model_config.n_map, p.loss, p.max_hops, p.head)

    def loss(self, batch: SceneBatch, out: dict[str, Tensor],
             node_mask: Tensor | None) -> dict[str, Tensor]:
        if batch.node_d2i is None:
            raise ValueError("the d2i task needs batch.node_d2i")
        keep = batch.node_d2i >= 1
        d = batch.node_d2i[keep]
        count = keep.sum()
        pred = upcast(self.head(out["node_feat"][keep]))
        if self.kind == "regression":
            target = d2i_regression_target(d, self.max_hops).to(pred.dtype)
            loss = masked_mean((pred.squeeze(-1) - target).square(), count)
            return {"pretext": loss, "d2i_num": count}
        target = d2i_class(d, self.max_hops)
        loss = F.cross_entropy(pred, target, reduction="sum") / count.clamp(min=1)
        acc = masked_mean((pred.argmax(-1) == target).float(), count)
        return {"pretext": loss, "d2i_acc": acc.detach(), "d2i_num": count}
