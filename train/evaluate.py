"""The `evaluate` stage: Argoverse v1 metrics on val (docs/method.md#metrics), forecasts, figure.

Writes into `EvaluateParams.out`, each file atomically:

- `metrics.json`: sorted keys. `minADE_K`, `minFDE_K`, `MR_K`, `brier_minFDE_K` (K = 1, 6)
  of the model and, prefixed `cv_`, of the one-mode constant-velocity baseline on the same inputs
  (so its K = 6 values equal K = 1); `param_count` of the inference model; `num_scenes` scored
  (AGENT future valid at all 30 steps) and `num_scenes_excluded` (the others); `by_city` and,
  with maneuver labels, `by_maneuver` (pseudo-label): {group: {minADE_6, minFDE_6, MR_6,
  num_scenes}} — `dvc metrics show` lists them as e.g. `by_city.MIA.minFDE_6`.
- `forecasts.parquet`: one row per scene, every scene, in input order (schema `FORECASTS_SCHEMA`).
  All coordinates are in the **world (city) frame**, p_world = R(θ)ᵀ p_scene + orig; float32 keeps
  them to < 1 mm at Argoverse city coordinates. Fixed writer options: same inputs, same bytes.
- `scenes.png`: the first `figure_scenes` scenes (see `figure.plot_scenes`), if > 0.

Metrics are computed in float64 from the scene-frame outputs (distances do not depend on the
frame). `evaluate` scores inputs as given; noise (docs/method.md#validation-noise) is the loader's
job — `run_evaluate` reads the shards through `ShardDataset.for_evaluation`, which applies
`EvaluateParams`' noise (σ > 0) to the inputs of the model and the baseline, never to the truth.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_write, atomic_write_json, output_lock
from ssl_lanes.params import EvaluateParams

from ..pipeline.maneuvers.labels import CLASS_NAMES, read_labels
from .batch import SceneBatch, collate, scene_to_world
from .data import ShardDataset, evaluation_selection, make_loader
from .figure import plot_scenes
from .metrics import constant_velocity, scenario_metrics
from .model import SSLLanesNet
from .predict import Forecasts, forecast, inference_param_count, load_model

FORECASTS_VERSION = "1"


def forecasts_schema(num_modes: int = 6, horizon: int = 30) -> pa.Schema:
    """The forecasts file of a model with `num_modes` modes over `horizon` future steps."""
    return pa.schema(
        [
            pa.field("seq_id", pa.int64(), nullable=False),
            pa.field("city", pa.string(), nullable=False),
            pa.field("orig", pa.list_(pa.float64(), 2), nullable=False),
            pa.field("theta", pa.float64(), nullable=False),
            # (modes, horizon, 2) row-major, world frame, modes by descending probability
            pa.field("modes", pa.list_(pa.float32(), num_modes * horizon * 2), nullable=False),
            pa.field("probabilities", pa.list_(pa.float32(), num_modes), nullable=False),
            # (horizon, 2) world frame, NaN where gt_valid is False
            pa.field("gt", pa.list_(pa.float32(), horizon * 2), nullable=False),
            pa.field("gt_valid", pa.list_(pa.bool_(), horizon), nullable=False),
        ],
        metadata={"ssl_lanes.forecasts_version": FORECASTS_VERSION, "ssl_lanes.frame": "world"},
    )


#: The Argoverse v1 model's file: 6 modes, 30 steps.
FORECASTS_SCHEMA = forecasts_schema()


def metric_ks(num_modes: int) -> tuple[int, ...]:
    """The K of the metrics: 1 and 6 (the Argoverse benchmark's), or 1 and every mode when the
    model has fewer than 6."""
    return (1,) if num_modes == 1 else (1, min(6, num_modes))

#: Per-scene metrics (at the largest K) broken down by city and by maneuver class.
BREAKDOWN_METRICS = ("minADE", "minFDE", "MR")


def breakdown(per_scene: dict[str, np.ndarray], group: np.ndarray, names: list[str],
              where: np.ndarray | None = None) -> dict[str, dict[str, float | int]]:
    """{name: {metric: mean over the scenes of that group, num_scenes}} for each group name."""
    out: dict[str, dict[str, float | int]] = {}
    for name in names:
        sel = (group == name) if where is None else (group == name) & where
        out[name] = {k: float(v[sel].mean()) for k, v in per_scene.items()}
        out[name]["num_scenes"] = int(sel.sum())
    return out


@dataclass(frozen=True)
class EvalResult:
    metrics: dict[str, float | int]  # the content of metrics.json
    metrics_path: Path
    forecasts_path: Path
    figure_path: Path | None


def _batches(data: Iterable[SceneBatch | dict], batch_size: int
             ) -> Iterator[tuple[SceneBatch, list[dict] | None]]:
    """SceneBatches pass through; scene dicts are collated `batch_size` at a time."""
    chunk: list[dict] = []
    for item in data:
        if isinstance(item, SceneBatch):
            yield item, None
            continue
        chunk.append(item)
        if len(chunk) == batch_size:
            yield collate(chunk), chunk
            chunk = []
    if chunk:
        yield collate(chunk), chunk


def batch_scenes(batch: SceneBatch, count: int) -> list[dict]:
    """The first `count` scenes of a batch as scene dicts (the keys `plot_scenes` reads)."""
    a, n = batch.actor_offsets.tolist(), batch.node_offsets.tolist()
    out = []
    for b in range(min(count, batch.num_scenes)):
        actors, nodes = slice(a[b], a[b + 1]), slice(n[b], n[b + 1])
        scene = {"feats": batch.actor_feats[actors].transpose(1, 2).cpu().numpy(),
                 "ctrs": batch.actor_ctrs[actors].cpu().numpy(),
                 "node_ctrs": batch.node_ctrs[nodes].cpu().numpy(),
                 "node_feats": batch.node_feats[nodes].cpu().numpy(),
                 "intersect": batch.node_intersect[nodes].cpu().numpy()}
        if batch.seq_id is not None:
            scene["seq_id"] = int(batch.seq_id[b])
        if batch.actor_future is not None and batch.actor_future_valid is not None:
            scene["future"] = batch.actor_future[actors].cpu().numpy()
            scene["future_valid"] = batch.actor_future_valid[actors].cpu().numpy()
        out.append(scene)
    return out


def forecasts_table(fc: Forecasts, gt: np.ndarray, gt_valid: np.ndarray) -> pa.Table:
    """Rows of `forecasts.parquet`: `fc` plus scene-frame ground truth gt (B, T, 2)."""
    b = len(fc)
    world = scene_to_world(gt, fc.orig[:, None], fc.theta[:, None])
    gt_world = np.where(gt_valid[..., None], world, np.nan)

    def fixed(values: np.ndarray, value_type: pa.DataType) -> pa.Array:
        flat = np.ascontiguousarray(values).reshape(b, -1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), value_type),
                                                 flat.shape[1])

    return pa.Table.from_arrays([
        pa.array(fc.seq_id, pa.int64()), pa.array(fc.city, pa.string()),
        fixed(fc.orig, pa.float64()), pa.array(fc.theta, pa.float64()),
        fixed(fc.modes_world.astype(np.float32), pa.float32()),
        fixed(fc.probabilities.astype(np.float32), pa.float32()),
        fixed(gt_world.astype(np.float32), pa.float32()), fixed(gt_valid, pa.bool_()),
    ], schema=forecasts_schema(fc.modes.shape[1], fc.modes.shape[2]))


def evaluate(model: SSLLanesNet, data: Iterable[SceneBatch | dict], params: EvaluateParams,
             device: str | torch.device = "cpu") -> EvalResult:
    """Forecast every scene of `data` (a val loader of `SceneBatch`es carrying seq_id / city /
    orig / theta, or shard scene dicts), score the AGENT against the baseline, write the files.

    The model must be on `device`; it runs in eval mode without autograd (its mode is restored).
    """
    out = Path(params.out)
    out.mkdir(parents=True, exist_ok=True)
    metrics_path, forecasts_path = out / "metrics.json", out / "forecasts.parquet"
    cfg = model.config
    ks = metric_ks(cfg.num_mods)
    values: dict[str, list[np.ndarray]] = {}
    cities: list[str] = []
    maneuvers: list[np.ndarray] = []
    excluded: list[int] = []  # scenes per batch without a complete AGENT future
    fig_scenes: list[dict] = []
    fig_fc: list[Forecasts] = []

    def score(f: BinaryIO) -> None:
        writer = pq.ParquetWriter(f, forecasts_schema(cfg.num_mods, cfg.num_preds),
                                  compression="zstd", compression_level=9, use_dictionary=False)
        try:
            for batch, scenes in _batches(data, params.batch_size):
                batch = batch.to("cpu")
                if batch.actor_future is None or batch.actor_future_valid is None:
                    raise ValueError("evaluate needs scenes with futures (train/val split)")
                if batch.actor_future.shape[1] != cfg.num_preds:
                    raise ValueError(f"the scenes hold {batch.actor_future.shape[1]} future steps "
                                     f"but the model predicts {cfg.num_preds} (model.num_preds)")
                fc = forecast(model, batch, device)
                agent = batch.agent_index
                gt = batch.actor_future[agent].double().numpy()
                gt_valid = batch.actor_future_valid[agent].numpy()
                writer.write_table(forecasts_table(fc, gt, gt_valid), row_group_size=len(fc))

                full = gt_valid.all(1)
                excluded.append(int((~full).sum()))
                if batch.city is not None:
                    cities.extend(c for c, f in zip(batch.city, full.tolist(), strict=True) if f)
                if batch.maneuver is not None:
                    maneuvers.append(batch.maneuver.numpy()[full])
                feats = batch.actor_feats[agent].transpose(1, 2).double().numpy()
                cv = constant_velocity(feats, batch.actor_ctrs[agent].double().numpy(),
                                       horizon=cfg.num_preds)
                for prefix, pred, prob in (("", fc.modes, fc.probabilities),
                                           ("cv_", cv, np.ones(cv.shape[:2]))):
                    for k in ks:
                        per_scene = scenario_metrics(pred[full].astype(np.float64),
                                                     prob[full].astype(np.float64), gt[full], k)
                        for name, v in per_scene.items():
                            values.setdefault(f"{prefix}{name}_{k}", []).append(v)

                need = params.figure_scenes - len(fig_scenes)
                if need > 0:
                    fig_scenes.extend(scenes[:need] if scenes is not None
                                      else batch_scenes(batch, need))
                    fig_fc.append(fc.subset(slice(0, need)))
        finally:
            writer.close()

    atomic_write(forecasts_path, score)

    num_scenes = sum(v.shape[0] for v in values.get("minFDE_1", []))
    if num_scenes == 0:
        raise ValueError("no scene with a complete AGENT future to evaluate")
    metrics: dict[str, float | int] = {k: float(np.concatenate(v).mean())
                                       for k, v in values.items()}
    metrics.update(param_count=inference_param_count(model), num_scenes=num_scenes,
                   num_scenes_excluded=sum(excluded))
    per_scene = {f"{m}_{ks[-1]}": np.concatenate(values[f"{m}_{ks[-1]}"])
                 for m in BREAKDOWN_METRICS}
    if len(cities) == num_scenes:
        metrics["by_city"] = breakdown(per_scene, np.array(cities), sorted(set(cities)))
    if maneuvers:
        codes = np.concatenate(maneuvers)
        metrics["by_maneuver"] = breakdown(per_scene, np.array(CLASS_NAMES)[codes.clip(0)],
                                           [CLASS_NAMES[c] for c in sorted(set(codes.tolist()))
                                            if c >= 0], codes >= 0)
    atomic_write_json(metrics_path, metrics)

    figure_path = None
    if fig_scenes:
        figure_path = plot_scenes(fig_scenes, Forecasts.concat(fig_fc), out / "scenes.png",
                                  len(fig_scenes))
    return EvalResult(metrics, metrics_path, forecasts_path, figure_path)


def run_evaluate(model_path: str | Path, val_shard_dir: str | Path, params: EvaluateParams,
                 device: str | torch.device = "cpu", num_workers: int = 0,
                 labels_dir: str | Path | None = None) -> EvalResult:
    """`evaluate` of the exported model at `model_path` on the shards in `val_shard_dir`, in
    shard order, with `params`' validation noise and scene subset (`city`, `subset`). With the
    maneuvers stage's `labels_dir`, metrics.json also breaks minFDE₆ / MR₆ down by pseudo-label.
    Unusable shards (e.g. the test split, without futures) raise `DataError`. Holds the output
    folder's lock throughout: a second evaluate into it exits with one line naming the first."""
    with output_lock(params.out):
        model = load_model(model_path, device)
        labels = None
        if labels_dir is not None and (Path(labels_dir) / "val.parquet").exists():
            labels = read_labels(labels_dir, "val")
        elif evaluation_selection(params).needs_labels:
            raise DataError(Path(labels_dir or "data/maneuvers") / "val.parquet",
                            f"evaluate.subset {params.subset} needs the maneuver labels: run "
                            "`ssl-lanes maneuvers`")
        dataset = ShardDataset.for_evaluation(val_shard_dir, params, labels=labels,
                                              block_size=params.batch_size)
        try:
            return evaluate(model, make_loader(dataset, params.batch_size, num_workers), params,
                            device)
        except ValueError as exc:
            raise DataError(val_shard_dir, str(exc)) from None
