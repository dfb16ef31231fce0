"""The `pretrain` stage: the lane-masking model whose map encoder initialises `train` when
`train.init_map` is `pretrain` — the paper's recipe for its analysis models.

It is an ordinary training run (baseline + lane masking, `trainer.run_training`) with its own
section of params.yaml: schedule, rotation and mask settings under `pretrain`, the architecture
and prediction loss from `model` and `loss` (the encoder must fit the model it initialises). It
sees exactly the training scenes of the run it initialises — `train.fraction`, `train.city`,
`train.other_city_fraction`, `train.maneuver_balance` — so a limited-data or new-city row never
pretrains on scenes its training withholds, and its seed is `train.seed` (one encoder per seed)
unless `pretrain.seed` pins one. So DVC retrains it when those change, never for a `mask`,
pretext or other `train` experiment. With `pretrain.steps: 0` (the default) nothing is
trained: the stage writes the seeded, untrained model in seconds, marked `trained_steps: 0`,
which `init_map: pretrain` refuses — the default pipeline pays nothing for a stage it does not
use.

Outputs: `<pretrain.out>/model.pt` (exported model); `<pretrain.out>/checkpoints/` holds resume
state (not a DVC output); `results/pretrain/` (DVCLive; with steps 0 just metrics.json).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from ssl_lanes.files import atomic_write_json
from ssl_lanes.params import Params, TrainParams

from .model import SSLLanesNet
from .predict import export_model
from .trainer import run_training


def pretrain_seed(params: Params) -> int:
    """`pretrain.seed`, or `train.seed` when it is null (the default)."""
    return params.train.seed if params.pretrain.seed is None else params.pretrain.seed


def pretrain_params(params: Params) -> Params:
    """The Params of the pretraining run: lane masking with the `pretrain` section's schedule
    and mask settings, the `model` and `loss` sections, the training run's scene selection and
    seed, runtime options at their defaults."""
    p = params.pretrain
    t = params.train
    own = TrainParams(out=p.out, batch_size=p.batch_size, steps=max(p.steps, 1), lr=p.lr,
                      lr_decay_at=p.lr_decay_at, lr_after=p.lr_after,
                      pretext_weight=p.pretext_weight, rotation=p.rotation)
    # the training run's scenes and seed: five fields of `train`, the rest its own
    train = dataclasses.replace(own, seed=pretrain_seed(params), fraction=t.fraction,
                                city=t.city, other_city_fraction=t.other_city_fraction,
                                maneuver_balance=t.maneuver_balance)
    return Params(model=params.model, loss=params.loss, pretext="mask", mask=p.mask, train=train)


def run_pretraining(params: Params, shards_dir: str | Path,
                    labels_dir: str | Path | None = None,
                    results_dir: str | Path = "results/pretrain",
                    max_steps: int | None = None) -> Path:
    """Train (or, with `pretrain.steps: 0`, only write) `<pretrain.out>/model.pt`; `labels_dir`
    (the maneuver labels) is read when `train.maneuver_balance` selects scenes by label."""
    p = params.pretrain
    out = Path(p.out)
    if p.steps == 0:
        torch.manual_seed(pretrain_seed(params))
        path = export_model(SSLLanesNet(params.model), out / "model.pt", trained_steps=0)
        atomic_write_json(Path(results_dir) / "metrics.json", {"train": {"steps": 0}})
        return path
    summary = run_training(pretrain_params(params), shards_dir, labels_dir=labels_dir,
                           results_dir=results_dir, max_steps=max_steps)
    return Path(summary.model_path)


__all__ = ["pretrain_params", "pretrain_seed", "run_pretraining"]
