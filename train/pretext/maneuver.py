"""Maneuver classification (docs/method.md#maneuver-classification): AGENT feature → one of the six
maneuver classes of the maneuvers stage (`batch.maneuver`, −1 = no label)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ssl_lanes.params import HeadKind, ModelParams, Params
from ssl_lanes.pipeline.types import Maneuver

from ..batch import SceneBatch
from .base import PretextTask, decoder, upcast

NUM_MANEUVERS = len(Maneuver)


def inverse_frequency_weights(class_counts: np.ndarray) -> Tensor:
    """w_c = n / (C · n_c) over the C classes seen (n_c > 0), so that the mean weight over the
    train set is 1; classes never seen get 0."""
    counts = torch.as_tensor(np.asarray(class_counts), dtype=torch.float64)
    if counts.shape != (NUM_MANEUVERS,) or bool((counts < 0).any()) or counts.sum() <= 0:
        raise ValueError(f"class_counts must be {NUM_MANEUVERS} non-negative counts, not all 0")
    weights = counts.sum() / ((counts > 0).sum() * counts.clamp(min=1))
    return torch.where(counts > 0, weights, 0.0).float()


class ManeuverClassification(PretextTask):
    """Cross-entropy of the AGENT's maneuver, optionally class-weighted (weighted mean
    Σ w_y ℓ / Σ w_y, as `F.cross_entropy`); scenes labelled −1 are left out."""

    name = "maneuver"

    def __init__(self, n_actor: int, class_weight: Tensor | None = None,
                 head: HeadKind = "linear") -> None:
        super().__init__()
        self.head = decoder(n_actor, NUM_MANEUVERS, head)
        self.register_buffer("class_weight", class_weight, persistent=False)

    @classmethod
    def from_params(cls, params: Params, model_config: ModelParams,
                    class_counts: np.ndarray | None = None) -> ManeuverClassification:
        weight = None
        if params.maneuver.class_weights == "inverse_frequency":
            if class_counts is None:
                raise ValueError("maneuver.class_weights inverse_frequency needs class_counts")
            weight = inverse_frequency_weights(class_counts)
        return cls(model_config.n_actor, weight, params.maneuver.head)

    def loss(self, batch: SceneBatch, out: dict[str, Tensor],
             node_mask: Tensor | None) -> dict[str, Tensor]:
        if batch.maneuver is None:
            raise ValueError("the maneuver task needs batch.maneuver")
        keep = batch.maneuver >= 0
        label = batch.maneuver[keep]
        logits = upcast(self.head(out["actor_feat"][batch.agent_index[keep]]))
        nll = F.cross_entropy(logits, label, reduction="none")
        weight = (self.class_weight[label].to(nll.dtype) if self.class_weight is not None
                  else torch.ones_like(nll))
        loss = (weight * nll).sum() / weight.sum().clamp(min=1e-12)
        count = keep.sum()
        acc = (logits.argmax(-1) == label).sum() / count.clamp(min=1)
        return {"pretext": loss, "maneuver_acc": acc.detach(), "maneuver_num": count}
