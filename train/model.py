"""The SSL-Lanes baseline (docs/method.md#model): LaneGCN with 2 map fuse blocks, no A2M / M2M.

ActorNet → MapNet → M2A (actors ← lane nodes) → A2A (actors ← actors) → PredNet (6 modes, AttDest
scores). 1,842,601 parameters; module and parameter names follow LaneGCN's `lanegcn.py`. Pretext
heads live in `pretext_heads` and are left out of `inference_state_dict()`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ssl_lanes.params import ModelParams
from ssl_lanes.pipeline.shards import NUM_SCALES

from .batch import SceneBatch
from .layers import (
    Att,
    Conv1d,
    GroupNorm1,
    Linear,
    LinearRes,
    Res1d,
    pair_index,
    relation_conv,
    sparse_operator,
)


class ActorNet(nn.Module):
    """1-D conv FPN over the observed steps; (A, 3, T) → (A, n_actor) at the last step (T = 20
    on Argoverse v1, 50 on Argoverse 2)."""

    def __init__(self, n_actor: int) -> None:
        super().__init__()
        n_in, n_out = 3, (32, 64, 128)
        groups = []
        for i, width in enumerate(n_out):
            blocks = [Res1d(n_in, width, stride=1 if i == 0 else 2), Res1d(width, width)]
            groups.append(nn.Sequential(*blocks))
            n_in = width
        self.groups = nn.ModuleList(groups)
        self.lateral = nn.ModuleList(Conv1d(width, n_actor, act=False) for width in n_out)
        self.output = Res1d(n_actor, n_actor)

    def forward(self, feats: Tensor) -> Tensor:
        outputs = []
        out = feats
        for group in self.groups:
            out = group(out)
            outputs.append(out)
        out = self.lateral[-1](outputs[-1])
        for i in range(len(outputs) - 2, -1, -1):
            # ×2 linear upsampling; to the lateral's length, which is odd for some histories
            # (50 steps: 50 → 25 → 13) and equals 2 × for Argoverse v1's 20 (same values)
            lateral = self.lateral[i](outputs[i])
            out = F.interpolate(out, size=lateral.shape[-1], mode="linear", align_corners=False)
            out = out + lateral
        return self.output(out)[:, :, -1]


class MapNet(nn.Module):
    """Lane-graph conv: input MLPs, then `num_fuse` residual fuse blocks over 15 relations.

    A fuse block computes t = Σ_r A_r x W_r (r = ctr, pre_s, suc_s, left, right; A_ctr = I) as one
    GEMM of x against all W_r, then one sparse product with the stacked adjacency
    (see `relation_operator`). The (N, 15·n_map) product and its gradient go to a scratch buffer
    kept between calls (one per device and dtype; ~300 MB at 32 Argoverse scenes): on CPU a fresh
    tensor of that size per block and pass costs more in page faults than the GEMM itself. The
    buffer carries no value from one call to the next, so several graphs may be in flight; it is
    not for concurrent forwards of one module from several threads.
    """

    def __init__(self, n_map: int, num_scales: int, num_fuse: int) -> None:
        super().__init__()
        self.input = nn.Sequential(nn.Linear(2, n_map), nn.ReLU(inplace=True),
                                   Linear(n_map, n_map, act=False))
        self.seg = nn.Sequential(nn.Linear(2, n_map), nn.ReLU(inplace=True),
                                 Linear(n_map, n_map, act=False))
        scales = [f"{kind}{s}" for s in range(num_scales) for kind in ("pre", "suc")]
        fuse: dict[str, nn.ModuleList] = {}
        for key in ["ctr", "norm", "ctr2", "left", "right", *scales]:
            if key == "norm":
                fuse[key] = nn.ModuleList(GroupNorm1(n_map) for _ in range(num_fuse))
            elif key == "ctr2":
                fuse[key] = nn.ModuleList(Linear(n_map, n_map, act=False) for _ in range(num_fuse))
            else:
                fuse[key] = nn.ModuleList(nn.Linear(n_map, n_map, bias=False)
                                          for _ in range(num_fuse))
        self.fuse = nn.ModuleDict(fuse)
        self.relations = (["ctr"] + [f"pre{s}" for s in range(num_scales)]
                          + [f"suc{s}" for s in range(num_scales)] + ["left", "right"])
        self._scratch: dict[tuple[torch.device, torch.dtype], Tensor] = {}

    def __getstate__(self) -> dict[str, object]:
        return {**self.__dict__, "_scratch": {}}  # copies and pickles leave the buffer behind

    def scratch(self, numel: int, like: Tensor) -> Tensor:
        """A flat buffer of at least `numel` elements of `like`'s dtype and device."""
        key = (like.device, like.dtype)
        buf = self._scratch.get(key)
        if buf is None or buf.numel() < numel:
            self._scratch.pop(key, None)
            buf = self._scratch[key] = like.new_empty(numel)
        return buf

    def relation_operator(self, batch: SceneBatch, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """CSR S (N, R·N) with S[u, v·R + r] = #edges (u, v) of relation r, and its transpose."""
        edges = [*batch.pre, *batch.suc, batch.left, batch.right]
        n, num_rel = batch.num_nodes, len(self.relations)
        if len(edges) + 1 != num_rel:
            raise ValueError(f"batch has {len(edges) + 1} relations, model expects {num_rel}")
        nodes = torch.arange(n, device=batch.node_ctrs.device)
        rows = torch.cat([nodes, *(e[:, 0] for e in edges)])
        src = torch.cat([nodes, *(e[:, 1] for e in edges)])
        counts = torch.tensor([n, *(e.shape[0] for e in edges)], device=nodes.device)
        cols = src * num_rel + torch.repeat_interleave(
            torch.arange(num_rel, device=nodes.device), counts)
        return (sparse_operator(rows, cols, (n, n * num_rel), dtype),
                sparse_operator(cols, rows, (n * num_rel, n), dtype))

    def forward(self, ctrs: Tensor, feats: Tensor, op: Tensor, op_t: Tensor) -> Tensor:
        feat = F.relu(self.input(ctrs) + self.seg(feats), inplace=True)
        res = feat
        scratch = self.scratch(op.shape[1] * feat.shape[1], feat)
        for i in range(len(self.fuse["ctr"])):
            weight = torch.cat([self.fuse[key][i].weight for key in self.relations])
            temp = relation_conv(feat, weight, op, op_t, scratch, len(self.relations))
            feat = self.fuse["ctr2"][i](F.relu(self.fuse["norm"][i](temp), inplace=True))
            feat = F.relu(feat + res, inplace=True)
            res = feat
        return feat


class M2A(nn.Module):
    """Actors attend to lane nodes (2 `Att` layers)."""

    def __init__(self, n_actor: int, n_map: int, num_layers: int = 2) -> None:
        super().__init__()
        self.att = nn.ModuleList(Att(n_actor, n_map) for _ in range(num_layers))

    def forward(self, actors: Tensor, actor_ctrs: Tensor, nodes: Tensor, node_ctrs: Tensor,
                pairs: tuple[Tensor, Tensor]) -> Tensor:
        for att in self.att:
            actors = att(actors, actor_ctrs, nodes, node_ctrs, pairs)
        return actors


class A2A(nn.Module):
    """Actors attend to actors (2 `Att` layers; each layer's contexts are its inputs)."""

    def __init__(self, n_actor: int, num_layers: int = 2) -> None:
        super().__init__()
        self.att = nn.ModuleList(Att(n_actor, n_actor) for _ in range(num_layers))

    def forward(self, actors: Tensor, actor_ctrs: Tensor, pairs: tuple[Tensor, Tensor]) -> Tensor:
        for att in self.att:
            actors = att(actors, actor_ctrs, actors, actor_ctrs, pairs)
        return actors


class AttDest(nn.Module):
    """Mode feature = Linear([dist(actor centre − mode endpoint), actor feature])."""

    def __init__(self, n_agt: int) -> None:
        super().__init__()
        self.dist = nn.Sequential(nn.Linear(2, n_agt), nn.ReLU(inplace=True), Linear(n_agt, n_agt))
        self.agt = Linear(2 * n_agt, n_agt)

    def forward(self, agts: Tensor, agt_ctrs: Tensor, dest_ctrs: Tensor) -> Tensor:
        """agts (A, n), agt_ctrs (A, 2), dest_ctrs (A, M, 2) → (A·M, n)."""
        num_agt, n = agts.shape
        dist = self.dist((agt_ctrs.unsqueeze(1) - dest_ctrs).reshape(-1, 2))
        w_dist, w_agt = self.agt.linear.weight.split(n, dim=1)
        pre = torch.mm(dist, w_dist.t()).view(num_agt, -1, n) + torch.mm(agts, w_agt.t())[:, None]
        return F.relu(self.agt.norm(pre.view(-1, n)), inplace=True)


def _group_norm_heads(x: Tensor, norms: list[GroupNorm1]) -> Tensor:
    """GN(1 group) of (M, A, C) rows with head m's affine taken from norms[m]."""
    weight = torch.stack([nrm.weight for nrm in norms]).unsqueeze(1)
    bias = torch.stack([nrm.bias for nrm in norms]).unsqueeze(1)
    return torch.addcmul(bias, F.layer_norm(x, x.shape[-1:], eps=norms[0].eps), weight)


class PredNet(nn.Module):
    """6 regression heads (LinearRes → linear) run as batched matmuls, AttDest + score head."""

    def __init__(self, n_actor: int, num_mods: int, num_preds: int) -> None:
        super().__init__()
        self.pred = nn.ModuleList(
            nn.Sequential(LinearRes(n_actor, n_actor), nn.Linear(n_actor, 2 * num_preds))
            for _ in range(num_mods)
        )
        self.att_dest = AttDest(n_actor)
        self.cls = nn.Sequential(LinearRes(n_actor, n_actor), nn.Linear(n_actor, 1))

    def _regress(self, actors: Tensor) -> Tensor:
        """All heads at once: (A, n) → (M, A, 2T), equal to stacking `self.pred[m](actors)`."""
        res = [head[0] for head in self.pred]
        out = [head[1] for head in self.pred]
        w1 = torch.stack([r.linear1.weight for r in res]).transpose(1, 2)
        w2 = torch.stack([r.linear2.weight for r in res]).transpose(1, 2)
        h = torch.matmul(actors.unsqueeze(0), w1)
        h = F.relu(_group_norm_heads(h, [r.norm1 for r in res]), inplace=True)
        h = _group_norm_heads(torch.bmm(h, w2), [r.norm2 for r in res])
        h = F.relu(h + actors.unsqueeze(0), inplace=True)
        w_out = torch.stack([o.weight for o in out]).transpose(1, 2)
        b_out = torch.stack([o.bias for o in out]).unsqueeze(1)
        return torch.baddbmm(b_out, h, w_out)

    def forward(self, actors: Tensor, actor_ctrs: Tensor) -> tuple[Tensor, Tensor]:
        """→ reg (A, M, T, 2) in the scene frame and cls (A, M), both sorted by score."""
        num_agt, num_mods = actors.shape[0], len(self.pred)
        reg = self._regress(actors).transpose(0, 1).reshape(num_agt, num_mods, -1, 2)
        reg = reg + actor_ctrs[:, None, None, :]
        feats = self.att_dest(actors, actor_ctrs, reg[:, :, -1].detach())
        cls = self.cls(feats).view(num_agt, num_mods)
        cls, order = cls.sort(dim=1, descending=True, stable=True)
        return torch.take_along_dim(reg, order[:, :, None, None], dim=1), cls


class SSLLanesNet(nn.Module):
    """The baseline forecaster; `pretext_heads` holds the (jointly trained) pretext decoders."""

    def __init__(self, config: ModelParams | None = None) -> None:
        super().__init__()
        self.config = config = config or ModelParams()
        self.actor_net = ActorNet(config.n_actor)
        self.map_net = MapNet(config.n_map, NUM_SCALES, config.num_fuse)
        self.m2a = M2A(config.n_actor, config.n_map)
        self.a2a = A2A(config.n_actor)
        self.pred_net = PredNet(config.n_actor, config.num_mods, config.num_preds)
        self.pretext_heads = nn.ModuleDict()

    def forward(self, batch: SceneBatch, node_mask: Tensor | None = None) -> dict[str, Tensor]:
        """Forecast every actor of `batch`.

        node_mask: optional (ΣN,) bool, True = zero that node's centre and segment vector in the
        map encoder's input (lane masking). Attention geometry always uses the true centres.
        Returns reg (ΣA, M, T, 2) scene-frame trajectories and cls (ΣA, M) scores, both sorted by
        descending score; actor_feat (ΣA, n_actor) after A2A; node_feat (ΣN, n_map) after MapNet.
        """
        cfg = self.config
        actors = self.actor_net(batch.actor_feats)
        node_ctrs, node_feats = batch.node_ctrs, batch.node_feats
        if node_mask is not None:
            node_ctrs = node_ctrs.masked_fill(node_mask[:, None], 0.0)
            node_feats = node_feats.masked_fill(node_mask[:, None], 0.0)
        op, op_t = self.map_net.relation_operator(batch, node_feats.dtype)
        nodes = self.map_net(node_ctrs, node_feats, op, op_t)

        m2a_pairs = pair_index(batch.actor_ctrs, batch.actor_scene, batch.node_ctrs,
                               batch.node_scene, batch.num_scenes, cfg.m2a_dist)
        actors = self.m2a(actors, batch.actor_ctrs, nodes, batch.node_ctrs, m2a_pairs)
        a2a_pairs = pair_index(batch.actor_ctrs, batch.actor_scene, batch.actor_ctrs,
                               batch.actor_scene, batch.num_scenes, cfg.a2a_dist)
        actors = self.a2a(actors, batch.actor_ctrs, a2a_pairs)
        reg, cls = self.pred_net(actors, batch.actor_ctrs)
        return {"reg": reg, "cls": cls, "actor_feat": actors, "node_feat": nodes}

    def inference_state_dict(self) -> dict[str, Tensor]:
        """`state_dict()` without the pretext heads: what the exported forecaster needs."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("pretext_heads.")}
