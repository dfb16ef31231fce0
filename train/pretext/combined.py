"""Several pretext tasks trained together (beyond the paper, which names it as a limitation), and
learned loss weights for them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from ssl_lanes.params import ModelParams, Params

from ..batch import SceneBatch
from .base import PretextTask, upcast


class CombinedPretext(PretextTask):
    """The tasks of `pretext: [a, b, …]` in one forward pass of the model.

    Masking tasks' node masks are combined (a node masked for one is masked for all), so every
    other task sees the map features of the masked input — the masked nodes' inputs are zeroed,
    as in the lane-masking run. Each task keeps its own head and loss; `loss_terms` returns them
    separately for `train.pretext_weighting`, `loss` their plain sum.
    """

    def __init__(self, tasks: Sequence[PretextTask]) -> None:
        super().__init__()
        if len(tasks) < 2:
            raise ValueError("CombinedPretext needs two or more tasks")
        self.tasks = nn.ModuleList(tasks)
        self.name = "+".join(t.name for t in tasks)

    @classmethod
    def from_params(cls, params: Params, model_config: ModelParams,
                    class_counts: np.ndarray | None = None) -> CombinedPretext:
        from . import TASKS

        return cls([TASKS[n].from_params(params, model_config, class_counts)
                    for n in params.pretext_tasks])

    def node_mask(self, batch: SceneBatch, generator: torch.Generator) -> Tensor | None:
        masks = [m for t in self.tasks if (m := t.node_mask(batch, generator)) is not None]
        if not masks:
            return None
        return torch.stack(masks).any(0)

    def loss_terms(self, batch: SceneBatch, out: dict[str, Tensor],
                   node_mask: Tensor | None) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        terms: dict[str, Tensor] = {}
        diagnostics: dict[str, Tensor] = {}
        for task in self.tasks:
            t, d = task.loss_terms(batch, out, node_mask)
            terms.update(t)
            diagnostics.update(d)
        return terms, diagnostics

    def loss(self, batch: SceneBatch, out: dict[str, Tensor],
             node_mask: Tensor | None) -> dict[str, Tensor]:
        terms, diagnostics = self.loss_terms(batch, out, node_mask)
        return {"pretext": torch.stack(list(terms.values())).sum(), **diagnostics,
                **{f"pretext_{n}": v.detach() for n, v in terms.items()}}


class UncertaintyWeighting(nn.Module):
    """Homoscedastic-uncertainty loss weights (Kendall, Gal & Cipolla, CVPR 2018).

    One learned log-variance s_i per loss (the prediction loss and each pretext task):
    total = Σ_i exp(−s_i)·L_i + s_i. Each s_i starts at 0 (weight 1, the fixed weighting with
    `pretext_weight` 1) and settles near log L_i, so a loss that is large in its own units gets a
    small weight. Registered as a pretext head: optimised and checkpointed, never exported.
    """

    name = "uncertainty"

    def __init__(self, names: Sequence[str]) -> None:
        super().__init__()
        self.names = tuple(names)
        self.log_vars = nn.Parameter(torch.zeros(len(self.names)))

    def forward(self, terms: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """(weighted total, {"log_var_<name>": detached s_i}) of the losses `terms` by name."""
        s = upcast(self.log_vars)  # float32 at least, under autocast too
        total = sum(torch.exp(-s[i]) * upcast(terms[n]) + s[i] for i, n in enumerate(self.names))
        return total, {f"log_var_{n}": s[i].detach() for i, n in enumerate(self.names)}
