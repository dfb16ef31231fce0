"""The exported SSL-Lanes forecaster: save, load, and forecast the AGENT of preprocessed scenes.

    from itertools import islice
    from ssl_lanes.pipeline.shards import iter_scenes
    from ssl_lanes.train.predict import forecast, load_model
    model = load_model("data/train/model.pt")
    fc = forecast(model, list(islice(iter_scenes("data/shards/val"), 32)))  # fc.modes_world ...

An exported model file is `torch.save` of {"format": "ssl-lanes-model", "version": 1,
"model_config": asdict(ModelParams), "state_dict": inference_state_dict(), "param_count": n,
"trained_steps": optimiser steps behind it (None when unknown)}: the forecaster only, without
pretext heads, loadable with `weights_only=True`.
"""

from __future__ import annotations

import contextlib
import pickle
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_write
from ssl_lanes.params import ModelParams
from ssl_lanes.pipeline.shards import NUM_SCALES

from .batch import SceneBatch, collate, scene_to_world
from .model import SSLLanesNet

MODEL_FORMAT = "ssl-lanes-model"
MODEL_VERSION = 1


def inference_param_count(model: SSLLanesNet) -> int:
    """Parameters of the forecaster without the pretext heads (1,842,601 for the baseline)."""
    return sum(p.numel() for name, p in model.named_parameters()
               if not name.startswith("pretext_heads."))


def export_model(model: SSLLanesNet, path: str | Path, trained_steps: int | None = None) -> Path:
    """Write the inference model file (format in the module docstring), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in model.inference_state_dict().items()}
    payload = {"format": MODEL_FORMAT, "version": MODEL_VERSION,
               "model_config": asdict(model.config), "state_dict": state,
               "param_count": inference_param_count(model), "trained_steps": trained_steps}
    return atomic_write(path, lambda f: torch.save(payload, f))


def read_model_file(path: str | Path) -> dict:
    """The checked payload of an exported model file (DataError naming the file otherwise)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as exc:
        raise DataError(path, f"not a readable model file ({exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise DataError(path, f"not an exported {MODEL_FORMAT} file")
    if payload.get("version") != MODEL_VERSION:
        raise DataError(path, f"model file version {payload.get('version')}, this code reads "
                              f"{MODEL_VERSION}")
    return payload


def load_model(path: str | Path, device: str | torch.device = "cpu") -> SSLLanesNet:
    """An exported model file → `SSLLanesNet` in eval mode on `device`."""
    payload = read_model_file(path)
    cfg = dict(payload["model_config"])
    # files written while `model.num_scales` was a param record it; it was always the shards'
    if cfg.pop("num_scales", NUM_SCALES) != NUM_SCALES:
        raise DataError(path, f"built for {payload['model_config']['num_scales']} dilation "
                              f"scales; shards store {NUM_SCALES}")
    try:
        config = ModelParams(**cfg)
    except TypeError as exc:
        raise DataError(path, f"unexpected model_config ({exc})") from None
    model = SSLLanesNet(config)
    model.load_state_dict(payload["state_dict"])
    count = inference_param_count(model)
    if count != payload["param_count"]:
        raise DataError(path, f"param_count {payload['param_count']} != loaded {count}")
    return model.to(device).eval()


@dataclass(frozen=True)
class Forecasts:
    """The AGENT forecasts of B scenes, modes sorted by descending probability."""

    seq_id: np.ndarray  # (B,) int64
    city: list[str]
    orig: np.ndarray  # (B, 2) float64
    theta: np.ndarray  # (B,) float64
    modes: np.ndarray  # (B, M, T, 2) float32, scene frame
    modes_world: np.ndarray  # (B, M, T, 2) float64, world (city) frame
    probabilities: np.ndarray  # (B, M) float32: softmax of the scores, rows sum to 1

    def __len__(self) -> int:
        return int(self.seq_id.shape[0])

    def subset(self, index: slice | np.ndarray) -> Forecasts:
        """The scenes `index` selects (a slice or integer / boolean array)."""
        city = np.asarray(self.city, dtype=object)[index].tolist()
        return Forecasts(self.seq_id[index], city, self.orig[index], self.theta[index],
                         self.modes[index], self.modes_world[index], self.probabilities[index])

    @staticmethod
    def concat(parts: Sequence[Forecasts]) -> Forecasts:
        """The scenes of `parts`, in order."""
        return Forecasts(np.concatenate([p.seq_id for p in parts]),
                         [c for p in parts for c in p.city],
                         *(np.concatenate([getattr(p, k) for p in parts])
                           for k in ("orig", "theta", "modes", "modes_world", "probabilities")))


@contextlib.contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Eval mode and no autograd inside the block; the training flag is restored after."""
    training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            yield
    finally:
        model.train(training)


def forecast(model: SSLLanesNet, scenes: Sequence[dict] | SceneBatch,
             device: str | torch.device = "cpu") -> Forecasts:
    """Forecast the AGENT of each scene: shard scene dicts (`iter_scenes`, `ShardDataset`) or
    a `SceneBatch` collated from them (it must carry seq_id, city, orig and theta).

    The model must already be on `device`; it runs in eval mode without autograd.
    """
    batch = scenes if isinstance(scenes, SceneBatch) else collate(list(scenes))
    if batch.seq_id is None or batch.city is None or batch.orig is None or batch.theta is None:
        raise ValueError("scenes lack seq_id / city / orig / theta: pass shard scenes")
    with eval_mode(model):
        out = model(batch.to(device))
    agent = batch.agent_index.to(out["reg"].device)
    modes = out["reg"][agent].float().cpu().numpy()
    prob = torch.softmax(out["cls"][agent].float(), dim=1).cpu().numpy()  # order of the scores
    orig, theta = np.asarray(batch.orig, np.float64), np.asarray(batch.theta, np.float64)
    return Forecasts(batch.seq_id.cpu().numpy().astype(np.int64), list(batch.city), orig, theta,
                     modes, scene_to_world(modes, orig[:, None, None], theta[:, None, None]),
                     prob)
