"""The Argoverse 2 motion-forecasting submission: test-split forecasts in the official format.

One Parquet file, one row per (scenario, focal track, mode) — the layout av2's
`ChallengeSubmission.to_parquet` writes and `from_parquet` reads: `scenario_id` (string),
`track_id` (the focal track's id: the AGENT, the shards' first `track_ids`), `probability`
(float64; a scenario's rows sum to 1), `predicted_trajectory_x` / `predicted_trajectory_y`
(list<double> of the 60 future positions, world frame). At most `MAX_MODES` modes per scenario:
the model's best by score, probabilities renormalised over them. Rows follow the shards' scene
order, modes by descending probability; fixed writer options, so the same model and shards give
the same bytes. Needs AV2 shards (with their `scenario_id` column) and a 60-step model.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_write, file_output, output_lock

from ..pipeline.argoverse2.scenario import PRED_STEPS
from ..pipeline.shards import iter_scenes, shard_paths
from .batch import collate
from .data import SCENE_COLUMNS
from .model import SSLLanesNet
from .predict import forecast, load_model

MAX_MODES = 6
HORIZON = PRED_STEPS  # av2's AV2_SCENARIO_PRED_TIMESTEPS
SUBMISSION_SCHEMA = pa.schema([
    pa.field("scenario_id", pa.string(), nullable=False),
    pa.field("track_id", pa.string(), nullable=False),
    pa.field("probability", pa.float64(), nullable=False),
    pa.field("predicted_trajectory_x", pa.list_(pa.float64()), nullable=False),
    pa.field("predicted_trajectory_y", pa.list_(pa.float64()), nullable=False),
])


def submission_table(scenario_ids: list[str], track_ids: list[str], modes_world: np.ndarray,
                     probabilities: np.ndarray) -> pa.Table:
    """Rows for B scenes: modes_world (B, M, 60, 2) world frame and probabilities (B, M), modes
    sorted by descending probability; the first `MAX_MODES` are kept and renormalised."""
    b, m, t, _ = modes_world.shape
    k = min(m, MAX_MODES)
    prob = probabilities[:, :k].astype(np.float64)
    prob = prob / prob.sum(1, keepdims=True)
    traj = modes_world[:, :k].astype(np.float64).reshape(b * k, t, 2)

    def lists(values: np.ndarray) -> pa.Array:
        return pa.ListArray.from_arrays(pa.array(np.arange(0, b * k * t + 1, t, dtype=np.int32)),
                                        pa.array(np.ascontiguousarray(values).reshape(-1)))

    return pa.Table.from_arrays([
        pa.array(np.repeat(np.asarray(scenario_ids, dtype=object), k).tolist(), pa.string()),
        pa.array(np.repeat(np.asarray(track_ids, dtype=object), k).tolist(), pa.string()),
        pa.array(prob.reshape(-1), pa.float64()),
        lists(traj[..., 0]), lists(traj[..., 1]),
    ], schema=SUBMISSION_SCHEMA)


def _chunks(folder: Path, batch_size: int) -> Iterator[list[dict]]:
    chunk: list[dict] = []
    for scene in iter_scenes(folder, [*SCENE_COLUMNS, "track_ids"]):
        chunk.append(scene)
        if len(chunk) == batch_size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def write_submission(model: SSLLanesNet, shard_dir: str | Path, out: str | Path,
                     batch_size: int = 32, device: str | torch.device = "cpu") -> Path:
    """Forecast every scene of `shard_dir` and write the submission file `out` (atomically)."""
    shard_dir = Path(shard_dir)
    if not shard_paths(shard_dir):
        raise DataError(shard_dir, "no part-*.parquet shards")
    if model.config.num_preds != HORIZON:
        raise DataError(shard_dir, f"an Argoverse 2 submission has {HORIZON} future steps, the "
                                   f"model predicts {model.config.num_preds} (model.num_preds)")

    def write(f) -> None:
        writer = pq.ParquetWriter(f, SUBMISSION_SCHEMA, compression="zstd",
                                  compression_level=9, use_dictionary=False)
        try:
            for scenes in _chunks(shard_dir, batch_size):
                if "scenario_id" not in scenes[0]:
                    raise DataError(shard_dir, "shards without scenario_id: not Argoverse 2 "
                                               "shards (re-run preprocessing on an AV2 root)")
                fc = forecast(model, collate(scenes), device)
                table = submission_table([s["scenario_id"] for s in scenes],
                                         [str(s["track_ids"][0]) for s in scenes],
                                         fc.modes_world, fc.probabilities)
                writer.write_table(table, row_group_size=max(1, table.num_rows))
        finally:
            writer.close()

    return atomic_write(out, write)


def run_submission(model_path: str | Path, shard_dir: str | Path, out: str | Path,
                   batch_size: int = 32, device: str | torch.device = "cpu") -> Path:
    """`write_submission` of the exported model at `model_path`, holding `out`'s lock."""
    with output_lock(file_output(out)):
        return write_submission(load_model(model_path, device), shard_dir, out, batch_size,
                                device)
