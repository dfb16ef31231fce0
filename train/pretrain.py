"""The `pretrain` stage: the lane-masking model whose map encoder initialises `train` when
`train.init_map` is `pretrain` — the paper's final recipe (with `train.rotation: discrete12`).

It is an ordinary training run (baseline + lane masking, `trainer.run_training`) with its own
section of params.yaml: schedule, seed, rotation and mask settings under `pretrain`, the
architecture and prediction loss from `model` and `loss` (the encoder must fit the model it
initialises). So DVC retrains it only when those change, never for a `train`, `mask` or pretext
experiment. With `pretrain.steps: 0` (the default) nothing is trained: the stage writes the
seeded, untrained model in seconds, marked `trained_steps: 0`, which `init_map: pretrain`
refuses — the default pipeline pays nothing for a stage it does not use.

Outputs: `<pretrain.out>/model.pt` (exported model); `<pretrain.out>/checkpoints/` holds resume
state (not a DVC output); `results/pretrain/` (DVCLive; with steps 0 just metrics.json).
"""

from __future__ import annotations

from pathlib import Path

import torch

from ssl_lanes.files import atomic_write_json
from ssl_lanes.params import Params, TrainParams

from .model import SSLLanesNet
from .predict import export_model
from .trainer import run_training


def pretrain_params(params: Params) -> Params:
    """The Params of the pretraining run: lane masking with the `pretrain` section's schedule
    and mask settings, the `model` and `loss` sections, runtime options at their defaults."""
    p = params.pretrain
    train = TrainParams(out=p.out, batch_size=p.batch_size, steps=max(p.steps, 1), lr=p.lr,
                        lr_decay_at=p.lr_decay_at, lr_after=p.lr_after,
                        pretext_weight=p.pretext_weight, seed=p.seed, rotation=p.rotation)
    return Params(model=params.model, loss=params.loss, pretext="mask", mask=p.mask, train=train)


def run_pretraining(params: Params, shards_dir: str | Path,
                    results_dir: str | Path = "results/pretrain",
                    max_steps: int | None = None) -> Path:
    """Train (or, with `pretrain.steps: 0`, only write) `<pretrain.out>/model.pt`."""
    p = params.pretrain
    out = Path(p.out)
    if p.steps == 0:
        torch.manual_seed(p.seed)
        path = export_model(SSLLanesNet(params.model), out / "model.pt", trained_steps=0)
        atomic_write_json(Path(results_dir) / "metrics.json", {"train": {"steps": 0}})
        return path
    summary = run_training(pretrain_params(params), shards_dir, labels_dir=None,
                           results_dir=results_dir, max_steps=max_steps)
    return Path(summary.model_path)


__all__ = ["pretrain_params", "run_pretraining"]
