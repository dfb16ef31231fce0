"""LaneGCN building blocks (Liang et al. 2020) with fast paths that keep the same parameters.

Module and parameter names mirror LaneGCN's `layers.py` / `lanegcn.py`, so reference checkpoints
map onto these modules one to one. Every norm is GroupNorm with one group (docs/method.md#model).
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class GroupNorm1(nn.GroupNorm):
    """`nn.GroupNorm(1, C)`; on (N, C) inputs it runs as `layer_norm` over C (the same formula)."""

    def __init__(self, num_channels: int) -> None:
        super().__init__(1, num_channels)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() == 2:
            return F.layer_norm(x, (self.num_channels,), self.weight, self.bias, self.eps)
        return super().forward(x)


class Conv1d(nn.Module):
    """Bias-free 1-D conv → GN → optional ReLU."""

    def __init__(self, n_in: int, n_out: int, kernel_size: int = 3, stride: int = 1,
                 act: bool = True) -> None:
        super().__init__()
        self.conv = nn.Conv1d(n_in, n_out, kernel_size, stride=stride,
                              padding=(kernel_size - 1) // 2, bias=False)
        self.norm = GroupNorm1(n_out)
        self.act = act

    def forward(self, x: Tensor) -> Tensor:
        out = self.norm(self.conv(x))
        return F.relu(out, inplace=True) if self.act else out


class Res1d(nn.Module):
    """1-D residual block: conv → GN → ReLU → conv → GN + skip (1×1 conv + GN on reshape) → ReLU."""

    def __init__(self, n_in: int, n_out: int, kernel_size: int = 3, stride: int = 1) -> None:
        super().__init__()
        padding = (kernel_size - 1) // 2
        self.conv1 = nn.Conv1d(n_in, n_out, kernel_size, stride=stride, padding=padding,
                               bias=False)
        self.conv2 = nn.Conv1d(n_out, n_out, kernel_size, padding=padding, bias=False)
        self.bn1 = GroupNorm1(n_out)
        self.bn2 = GroupNorm1(n_out)
        self.downsample = (
            nn.Sequential(nn.Conv1d(n_in, n_out, 1, stride=stride, bias=False), GroupNorm1(n_out))
            if stride != 1 or n_in != n_out
            else None
        )

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        out = out + (x if self.downsample is None else self.downsample(x))
        return F.relu(out, inplace=True)


class Linear(nn.Module):
    """LaneGCN's `Linear`: bias-free linear → GN → optional ReLU."""

    def __init__(self, n_in: int, n_out: int, act: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(n_in, n_out, bias=False)
        self.norm = GroupNorm1(n_out)
        self.act = act

    def forward(self, x: Tensor) -> Tensor:
        out = self.norm(self.linear(x))
        return F.relu(out, inplace=True) if self.act else out


class LinearRes(nn.Module):
    """Residual MLP: linear → GN → ReLU → linear → GN + skip → ReLU (bias-free linears)."""

    def __init__(self, n_in: int, n_out: int) -> None:
        super().__init__()
        self.linear1 = nn.Linear(n_in, n_out, bias=False)
        self.linear2 = nn.Linear(n_out, n_out, bias=False)
        self.norm1 = GroupNorm1(n_out)
        self.norm2 = GroupNorm1(n_out)
        self.transform = (
            nn.Sequential(nn.Linear(n_in, n_out, bias=False), GroupNorm1(n_out))
            if n_in != n_out
            else None
        )

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.norm1(self.linear1(x)), inplace=True)
        out = self.norm2(self.linear2(out))
        out = out + (x if self.transform is None else self.transform(x))
        return F.relu(out, inplace=True)


def pair_index(tgt_ctrs: Tensor, tgt_scene: Tensor, ctx_ctrs: Tensor, ctx_scene: Tensor,
               num_scenes: int, dist_th: float, max_block: int = 1 << 22) -> tuple[Tensor, Tensor]:
    """All (target i, context j) pairs of the same scene with ‖c_i − c_j‖ ≤ `dist_th`.

    Contexts are laid out per scene (a stable sort by scene, so any order is accepted); each target
    is compared with the padded row of its scene's contexts, `max_block` distances at a time.
    Returns (hi, wi) int64, sorted by target and then by context order; empty when no pair exists.
    """
    device = tgt_ctrs.device
    empty = torch.zeros(0, dtype=torch.long, device=device)
    counts = torch.bincount(ctx_scene, minlength=num_scenes)
    width = int(counts.max()) if counts.numel() else 0
    if width == 0 or tgt_ctrs.shape[0] == 0:
        return empty, empty
    order = torch.argsort(ctx_scene, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    sorted_ctrs = ctx_ctrs[order]
    slots = torch.arange(width, device=device)
    step = max(1, max_block // width)
    his, wis = [], []
    for lo in range(0, tgt_ctrs.shape[0], step):
        scene = tgt_scene[lo:lo + step]
        valid = slots < counts[scene, None]
        slot = torch.where(valid, starts[scene, None] + slots, 0)
        diff = tgt_ctrs[lo:lo + step, None, :] - sorted_ctrs[slot]
        near = valid & (torch.sqrt((diff**2).sum(-1)) <= dist_th)
        i, k = near.nonzero(as_tuple=True)
        his.append(i + lo)
        wis.append(order[slot[i, k]])
    return torch.cat(his), torch.cat(wis)


class Att(nn.Module):
    """LaneGCN's spatial attention: targets aggregate messages from contexts within a radius.

    m_ij = W2 φ(W1 [dist(c_i − c_j), query(h_i), x_j]) with φ = GN → ReLU. W1 is split by input
    block, so only the distance MLP runs per pair: W1_q query(h) is computed per target and
    W1_x x per context, and W2 (linear) is applied after summing over j.
    """

    def __init__(self, n_agt: int, n_ctx: int) -> None:
        super().__init__()
        self.dist = nn.Sequential(nn.Linear(2, n_ctx), nn.ReLU(inplace=True), Linear(n_ctx, n_ctx))
        self.query = Linear(n_agt, n_ctx)
        self.ctx = nn.Sequential(Linear(3 * n_ctx, n_agt), nn.Linear(n_agt, n_agt, bias=False))
        self.agt = nn.Linear(n_agt, n_agt, bias=False)
        self.norm = GroupNorm1(n_agt)
        self.linear = Linear(n_agt, n_agt, act=False)

    def forward(self, agts: Tensor, agt_ctrs: Tensor, ctx: Tensor, ctx_ctrs: Tensor,
                pairs: tuple[Tensor, Tensor]) -> Tensor:
        """agts (T, n_agt), ctx (C, n_ctx), centres (·, 2), pairs from `pair_index`."""
        hi, wi = pairs
        w_dist, w_query, w_ctx = self.ctx[0].linear.weight.split(ctx.shape[1], dim=1)
        dist = self.dist(agt_ctrs[hi] - ctx_ctrs[wi])
        # the context term per pair or per context, whichever is fewer rows
        ctx_term = (torch.mm(ctx[wi], w_ctx.t()) if hi.shape[0] < ctx.shape[0]
                    else torch.mm(ctx, w_ctx.t())[wi])
        pre = torch.mm(dist, w_dist.t()) + torch.mm(self.query(agts), w_query.t())[hi] + ctx_term
        msg = F.relu(self.ctx[0].norm(pre), inplace=True)
        agg = msg.new_zeros(agts.shape[0], msg.shape[1]).index_add_(0, hi, msg)
        out = self.agt(agts) + torch.mm(agg, self.ctx[1].weight.t())
        out = self.linear(F.relu(self.norm(out), inplace=True))
        return F.relu(out + agts, inplace=True)


def sparse_operator(rows: Tensor, cols: Tensor, shape: tuple[int, int],
                    dtype: torch.dtype) -> Tensor:
    """CSR matrix with a 1 at every (row, col) pair (duplicates add up)."""
    order = torch.argsort(rows * shape[1] + cols)
    crow = torch.zeros(shape[0] + 1, dtype=torch.long, device=rows.device)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=shape[0]), 0)
    values = torch.ones(rows.shape[0], dtype=dtype, device=rows.device)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta state")
        return torch.sparse_csr_tensor(crow, cols[order], values, size=shape,
                                       check_invariants=False)


class _RelationConv(torch.autograd.Function):
    """t = op @ (x Wᵀ).view(N·R, C): every relation's linear in one GEMM, then one sparse sum.

    The (N, R·C) product and, in backward, its gradient are written into `scratch` (reused
    between calls, see `MapNet`), so neither is re-allocated per block.
    """

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, op: Tensor, op_t: Tensor,  # type: ignore[override]
                scratch: Tensor, num_rel: int) -> Tensor:
        n, c_out = x.shape[0], weight.shape[0] // num_rel
        y = scratch[:n * weight.shape[0]].view(n, weight.shape[0])
        torch.mm(x, weight.t(), out=y)
        ctx.save_for_backward(x, weight)
        ctx.op_t, ctx.scratch = op_t, scratch
        return op @ y.view(n * num_rel, c_out)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        x, weight = ctx.saved_tensors
        n = x.shape[0]
        grad_y = ctx.scratch[:n * weight.shape[0]].view(ctx.op_t.shape[0], grad.shape[1])
        torch.addmm(grad_y, ctx.op_t, grad.contiguous(), beta=0, out=grad_y)
        grad_y = grad_y.view(n, weight.shape[0])
        grad_x = torch.mm(grad_y, weight) if ctx.needs_input_grad[0] else None
        grad_w = torch.mm(grad_y.t(), x) if ctx.needs_input_grad[1] else None
        return grad_x, grad_w, None, None, None, None


def relation_conv(x: Tensor, weight: Tensor, op: Tensor, op_t: Tensor, scratch: Tensor,
                  num_rel: int) -> Tensor:
    """Σ_r A_r x W_rᵀ for x (N, C_in) and weight = [W_0; …; W_{R−1}] (R·C, C_in).

    op (N, N·R) / op_t from `sparse_operator` with op[u, v·R + r] = A_r[u, v]; `scratch` holds at
    least N·R·C elements of x's dtype. Under autocast it runs in float32 (the sparse product
    has no reduced-precision kernels everywhere), with a float32 scratch of its own.
    """
    if torch.is_autocast_enabled(x.device.type):
        with torch.autocast(x.device.type, enabled=False):
            x32, w32 = x.float(), weight.float()
            if scratch.dtype != torch.float32:
                scratch = x32.new_empty(x32.shape[0] * w32.shape[0])
            return _RelationConv.apply(x32, w32, op.float(), op_t.float(), scratch, num_rel)
    return _RelationConv.apply(x, weight, op, op_t, scratch, num_rel)
