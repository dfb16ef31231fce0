"""Lane masking (docs/method.md#lane-masking): zero ⌊m_a·n⌋ nodes of every lane, rebuild them."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ssl_lanes.params import CentreUnits, HeadKind, MaskMode, ModelParams, Params

from ..batch import SceneBatch
from .base import PretextTask, decoder, masked_mean, upcast

#: Metres per unit of the reconstructed centres in `ctr_units: range`: the half-width of the
#: ±100 m scene crop, so centres lie in about [−1, 1] like the segment vectors.
RANGE_METRES = 100.0

#: Added to ratio·n before the floor, so that a product float rounding puts just below an integer
#: (0.57 · 100 = 56.99…) still counts as that integer.
_FLOOR_EPS = 1e-9


def group_mask(groups: Tensor, ratio: float, generator: torch.Generator) -> Tensor:
    """(n,) bool with exactly ⌊ratio · size⌋ distinct random members of every group set.

    groups (n,) int64 ≥ 0 in any order. One random key per member; a stable sort by group of the
    key-sorted members ranks each group's members in random order; a member is chosen when its
    rank is below its group's quota. Keys come from `generator` on its own device.
    """
    n = groups.shape[0]
    keys = torch.rand(n, generator=generator, device=generator.device).to(groups.device)
    order = torch.argsort(keys)
    order = order[torch.argsort(groups[order], stable=True)]
    sizes = torch.bincount(groups)
    starts = torch.cumsum(sizes, 0) - sizes
    rank = torch.empty_like(groups)
    rank[order] = torch.arange(n, device=groups.device) - starts[groups[order]]
    quota = torch.floor(ratio * sizes.double() + _FLOOR_EPS).long()
    return rank < quota[groups]


class LaneMasking(PretextTask):
    """Reconstruct the segment vector and centre of masked nodes from their MapNet features.

    mode "lane": ⌊ratio · n⌋ nodes of every lane (needs `batch.node_lane`); "random": ⌊ratio · n⌋
    nodes of every scene, whatever their lane. Loss = seg_weight · MSE(segment) + ctr_weight ·
    MSE(centre) over the masked nodes (mean over nodes and x, y), against the original inputs;
    with ctr_units "range" the centre error is measured in units of `RANGE_METRES` (the literal
    rule, "metres", gives a centre MSE of ~10³ m² against a prediction loss of ~5).
    """

    name = "mask"

    def __init__(self, n_map: int, ratio: float = 0.4, mode: MaskMode = "lane",
                 seg_weight: float = 0.7, ctr_weight: float = 0.3,
                 ctr_units: CentreUnits = "range", head: HeadKind = "linear") -> None:
        super().__init__()
        self.ratio, self.mode = ratio, mode
        self.seg_weight, self.ctr_weight = seg_weight, ctr_weight
        self.ctr_scale = {"range": 1.0 / RANGE_METRES, "metres": 1.0}[ctr_units]
        self.seg = decoder(n_map, 2, head)
        self.ctr = decoder(n_map, 2, head)

    @classmethod
    def from_params(cls, params: Params, model_config: ModelParams,
                    class_counts: np.ndarray | None = None) -> LaneMasking:
        p = params.mask
        return cls(model_config.n_map, p.ratio, p.mode, p.seg_weight, p.ctr_weight, p.ctr_units,
                   p.head)

    def node_mask(self, batch: SceneBatch, generator: torch.Generator) -> Tensor:
        if self.mode == "random":
            return group_mask(batch.node_scene, self.ratio, generator)
        if batch.node_lane is None:
            raise ValueError("lane masking needs batch.node_lane (scenes without lane_idcs)")
        return group_mask(batch.node_lane, self.ratio, generator)

    def loss(self, batch: SceneBatch, out: dict[str, Tensor],
             node_mask: Tensor | None) -> dict[str, Tensor]:
        if node_mask is None:
            raise ValueError("lane masking loss needs the node_mask the model was run with")
        feat = out["node_feat"][node_mask]
        count = node_mask.sum()
        seg_err = upcast(self.seg(feat)) - batch.node_feats[node_mask]
        ctr_err = upcast(self.ctr(feat)) - batch.node_ctrs[node_mask] * self.ctr_scale
        seg = masked_mean(seg_err.square(), 2 * count)
        ctr = masked_mean(ctr_err.square(), 2 * count)
        return {"pretext": self.seg_weight * seg + self.ctr_weight * ctr,
                "mask_seg": seg.detach(), "mask_ctr": ctr.detach(), "mask_num": count}
