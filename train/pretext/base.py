"""The pretext-task interface, shared helpers, and how a task is plugged into `SSLLanesNet`."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn

from ssl_lanes.params import HeadKind, ModelParams, Params

from ..batch import SceneBatch
from ..layers import LinearRes
from ..model import SSLLanesNet


class PretextTask(nn.Module, ABC):
    """One self-supervised task: its decoder head(s) and its loss on the model's outputs.

    Per step: `mask = task.node_mask(batch, gen)`; `out = model(batch, mask)`;
    `task.loss(batch, out, mask)["pretext"]` is added to the prediction loss. Attached with
    `attach_pretext`, the task's parameters are optimised and checkpointed with the model but are
    not part of its inference weights.
    """

    name: ClassVar[str]  # a single task's: its `PretextTaskName`

    @classmethod
    @abstractmethod
    def from_params(cls, params: Params, model_config: ModelParams,
                    class_counts: np.ndarray | None = None) -> PretextTask:
        """Build the task from its `params` section."""

    def node_mask(self, batch: SceneBatch, generator: torch.Generator) -> Tensor | None:
        """(ΣN,) bool nodes whose inputs the model zeroes this step; None = no masking."""
        return None

    @abstractmethod
    def loss(self, batch: SceneBatch, out: dict[str, Tensor],
             node_mask: Tensor | None) -> dict[str, Tensor]:
        """{"pretext": scalar loss, plus detached diagnostics prefixed with the task name}."""

    def loss_terms(self, batch: SceneBatch, out: dict[str, Tensor],
                   node_mask: Tensor | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """({task name: its loss}, detached diagnostics): one term per task, for weighting."""
        got = dict(self.loss(batch, out, node_mask))
        return {self.name: got.pop("pretext")}, got


def attach_pretext(model: SSLLanesNet, task: nn.Module | None) -> None:
    """Register `task` (a task, or any training-only module with a `name`, such as the loss
    weighting) as `model.pretext_heads[task.name]` (on the model's device and dtype)."""
    if task is None:
        return
    ref = next(model.parameters())
    model.pretext_heads[task.name] = task.to(device=ref.device, dtype=ref.dtype)


def mlp_head(n_in: int, n_out: int) -> nn.Sequential:
    """LinearRes(n_in) → plain linear n_in → n_out (the shape of LaneGCN's prediction heads)."""
    return nn.Sequential(LinearRes(n_in, n_in), nn.Linear(n_in, n_out))


_DECODERS: dict[HeadKind, Callable[[int, int], nn.Module]] = {"linear": nn.Linear,
                                                              "mlp": mlp_head}


def decoder(n_in: int, n_out: int, kind: HeadKind = "linear") -> nn.Module:
    """A task's decoder: `linear`, the paper's linear transformation Θ_ss (one `nn.Linear`, as
    in the reference), or `mlp` (`mlp_head`)."""
    return _DECODERS[kind](n_in, n_out)


def upcast(x: Tensor) -> Tensor:
    """`x` in at least float32: autocast heads give bfloat16 / float16, losses are float32."""
    return x.float() if x.dtype in (torch.float16, torch.bfloat16) else x


def masked_mean(values: Tensor, count: Tensor) -> Tensor:
    """values.sum() / max(count, 1): a mean that is 0, not NaN, over an empty selection."""
    return values.sum() / count.clamp(min=1)
