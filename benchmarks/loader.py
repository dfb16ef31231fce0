"""Loader scenes/s (ShardDataset + collate) next to model scenes/s (SSLLanesNet fwd + bwd).

    python benchmarks/loader.py [--root DIR] [--shards DIR]   (default: a scratch folder)
                                [--batch 32] [--threads 2] [--model-batches 4]

Generates the `dense` synthetic root (400 train scenes) and preprocesses its train split with
the CLI first when the shards are absent. Loader figures: full epochs through `make_loader`
(wall clock from `iter()` to the last batch) for 0 and 1 workers, with and without random
rotation; the median over epochs 2..`--epochs` (persistent workers, warm page cache) and, in
brackets, the first epoch (worker start-up included). The model figure is the median forward +
backward (prediction loss) over the first `--model-batches` loader batches, `--threads` threads.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from ssl_lanes.train.batch import SceneBatch
from ssl_lanes.train.data import ShardDataset, make_loader
from ssl_lanes.train.losses import prediction_loss
from ssl_lanes.train.model import SSLLanesNet

PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def ensure_shards(root: Path, shards: Path) -> None:
    """Build the benchmark dataset with the CLI unless `shards/train` exists."""
    if (shards / "train").is_dir():
        return
    subprocess.run(["ssl-lanes", "synth", "--profile", "dense", "--out", str(root),
                    "--train", "400", "--val", "10", "--test", "10"], check=True)
    subprocess.run(["ssl-lanes", "--params", str(PARAMS), "preprocess", "--root", str(root),
                    "--out", str(shards), "--split", "train"], check=True)


def loader_rates(dataset: ShardDataset, batch: int, workers: int, epochs: int
                 ) -> tuple[float, float, int]:
    """Scenes/s of the first epoch (worker start-up, cold caches) and the median of the later
    ones (persistent workers), and the scenes per epoch."""
    loader = make_loader(dataset, batch, workers)
    rates = []
    for epoch in range(epochs):
        dataset.set_epoch(epoch)
        start = time.perf_counter()
        scenes = sum(b.num_scenes for b in loader)
        rates.append(scenes / (time.perf_counter() - start))
    return rates[0], statistics.median(rates[1:]), scenes


def model_rate(batches: list[SceneBatch]) -> float:
    """Scenes/s of forward + backward, median over `batches` after one warm-up step."""
    torch.manual_seed(0)
    model = SSLLanesNet()
    times = []
    for i, batch in enumerate([batches[0], *batches]):
        assert batch.actor_future is not None and batch.actor_future_valid is not None
        start = time.perf_counter()
        out = model(batch)
        loss = prediction_loss(out["reg"], out["cls"], batch.actor_future,
                               batch.actor_future_valid)
        model.zero_grad(set_to_none=True)
        loss["total"].backward()
        if i:
            times.append(time.perf_counter() - start)
    return batches[0].num_scenes / statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    scratch = Path(tempfile.gettempdir()) / "ssl-lanes-bench"
    parser.add_argument("--root", type=Path, default=scratch / "root")
    parser.add_argument("--shards", type=Path, default=scratch / "shards")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--model-batches", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=4, help="loader epochs per setting (>= 2)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ensure_shards(args.root, args.shards)
    folder = args.shards / "train"

    for rotation in ("none", "random"):
        for workers in (0, 1):
            dataset = ShardDataset(folder, rotation=rotation)
            first, rate, scenes = loader_rates(dataset, args.batch, workers, args.epochs)
            print(f"loader  rotation={rotation:<6} workers={workers}: {rate:7.0f} scenes/s "
                  f"(first epoch {first:.0f}; {scenes} scenes, batch {args.batch}, "
                  "incl. collate)")

    dataset = ShardDataset(folder)
    batches = []
    for b in make_loader(dataset, args.batch):
        if b.num_scenes == args.batch:
            batches.append(b)
        if len(batches) == args.model_batches:
            break
    nodes = statistics.mean(b.num_nodes for b in batches)
    actors = statistics.mean(b.num_actors for b in batches)
    print(f"model   fwd+bwd, {args.threads} threads: {model_rate(batches):7.1f} scenes/s "
          f"(batch {args.batch}: {nodes:.0f} nodes, {actors:.0f} actors on average)")


if __name__ == "__main__":
    main()
