"""Success/failure classification (docs/labels.md#success-and-failure): candidate lane nodes score
whether they are its goal, trained with the penalty-reduced focal loss."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from ssl_lanes.params import HeadKind, ModelParams, Params, SuccessPositives

from ..batch import SceneBatch
from ..layers import Att, Linear, pair_index
from ..losses import focal_loss
from .base import PretextTask, decoder, upcast


def success_targets(batch: SceneBatch, radius: float, epsilon: float,
                    positives: SuccessPositives = "anywhere") -> tuple[Tensor, Tensor]:
    """Candidates and labels of every scene at once: (cand (K,) int64 node indices, target (K,)).

    Target 1 where the node centre is within `epsilon` of its scene's AGENT's last valid future
    position, else 0. Candidates: every positive, wherever it lies (`positives="anywhere"`, the
    reference's rule: a fast AGENT's goal is often beyond `radius`), plus the nodes within
    `radius` of the AGENT at step 19 as negatives; with `positives="radius"` only nodes within
    `radius` are candidates at all. Scenes whose AGENT has no valid future step contribute none.
    """
    if batch.actor_future is None or batch.actor_future_valid is None:
        raise ValueError("the success task needs actor futures (train / val batches)")
    agent = batch.agent_index
    valid = batch.actor_future_valid[agent]
    steps = torch.arange(valid.shape[1], device=valid.device)
    last = torch.where(valid, steps, -1).amax(1)
    end = batch.actor_future[agent, last.clamp(min=0)]  # (B, 2)
    scene = batch.node_scene
    near = torch.linalg.vector_norm(batch.node_ctrs - batch.actor_ctrs[agent][scene], dim=-1)
    goal = torch.linalg.vector_norm(batch.node_ctrs - end[scene], dim=-1)
    pick = near <= radius
    if positives == "anywhere":
        pick = pick | (goal <= epsilon)
    cand = torch.nonzero(pick & (last >= 0)[scene]).squeeze(1)
    return cand, (goal[cand] <= epsilon).to(batch.node_ctrs.dtype)


class SuccessClassification(PretextTask):
    """Candidate nodes attend to the actors (LaneGCN's A2M: meta fusion of turn / control /
    intersect, then 2 `Att` layers, actors within `att_dist`), then the decoder → 1 logit."""

    name = "success"

    def __init__(self, n_map: int, n_actor: int, radius: float = 30.0, epsilon: float = 2.0,
                 att_dist: float = 8.0, alpha: float = 2.0, beta: float = 4.0,
                 positives: SuccessPositives = "anywhere", head: HeadKind = "linear") -> None:
        super().__init__()
        self.radius, self.epsilon, self.att_dist = radius, epsilon, att_dist
        self.alpha, self.beta, self.positives = alpha, beta, positives
        self.meta = Linear(n_map + 4, n_map)
        self.att = nn.ModuleList(Att(n_map, n_actor) for _ in range(2))
        self.head = decoder(n_map, 1, head)

    @classmethod
    def from_params(cls, params: Params, model_config: ModelParams,
                    class_counts: np.ndarray | None = None) -> SuccessClassification:
        p = params.success
        return cls(model_config.n_map, model_config.n_actor, p.radius, p.epsilon, p.att_dist,
                   p.alpha, p.beta, p.positives, p.head)

    def logits(self, batch: SceneBatch, out: dict[str, Tensor], cand: Tensor) -> Tensor:
        """(K,) success logits of the candidate nodes `cand`."""
        feat = out["node_feat"][cand]
        meta = torch.cat([feat, batch.node_turn[cand].to(feat.dtype),
                          batch.node_control[cand, None].to(feat.dtype),
                          batch.node_intersect[cand, None].to(feat.dtype)], 1)
        feat = self.meta(meta)
        ctrs, scene = batch.node_ctrs[cand], batch.node_scene[cand]
        pairs = pair_index(ctrs, scene, batch.actor_ctrs, batch.actor_scene, batch.num_scenes,
                           self.att_dist)
        for att in self.att:
            feat = att(feat, ctrs, out["actor_feat"], batch.actor_ctrs, pairs)
        return self.head(feat).squeeze(-1)

    def loss(self, batch: SceneBatch, out: dict[str, Tensor],
             node_mask: Tensor | None) -> dict[str, Tensor]:
        cand, target = success_targets(batch, self.radius, self.epsilon, self.positives)
        logits = upcast(self.logits(batch, out, cand))
        loss = focal_loss(logits, target.to(logits.dtype), self.alpha, self.beta)
        return {"pretext": loss, "success_num_pos": (target == 1).sum(),
                "success_num_cand": torch.tensor(cand.shape[0], device=cand.device)}
