"""Time one SSLLanesNet training step and inference on an Argoverse-sized random batch.

    python benchmarks/model_step.py [--scenes 32] [--repeats 5] [--threads 2] [--reference]
                                    [--shards data/shards/train]

The batch: the first `--scenes` scenes of a shard folder (`--shards`, e.g. the `dense` synthetic
profile preprocessed), or random scenes of 133 lanes × 9 nodes (≈ 1,200 nodes, dilated pre/suc,
left/right) and ~15 actors each. Reports the median seconds of forward + backward (prediction
loss) and of no-grad inference, and the process's peak RSS. `--reference` alternates each timed
step with the LaneGCN-style loop implementation (`ssl_lanes.testing.reference_forward`, the
oracle of tests/test_model.py) on the same batch and prints the ratio (this machine is noisy; the
ratio is the comparable figure).
"""

from __future__ import annotations

import argparse
import itertools
import resource
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ssl_lanes.pipeline.shards import iter_scenes
from ssl_lanes.testing import random_scene, reference_forward
from ssl_lanes.train.batch import SceneBatch, collate
from ssl_lanes.train.losses import prediction_loss
from ssl_lanes.train.model import SSLLanesNet


def make_batch(num_scenes: int, seed: int = 0, shards: Path | None = None) -> SceneBatch:
    if shards is not None:
        return collate(list(itertools.islice(iter_scenes(shards), num_scenes)))
    rng = np.random.default_rng(seed)
    return collate([random_scene(rng, num_lanes=133, num_actors=int(rng.integers(10, 21)))
                    for _ in range(num_scenes)])


def train_step(model: SSLLanesNet, batch: SceneBatch,
               forward: Callable[[SceneBatch], dict[str, torch.Tensor]]) -> float:
    assert batch.actor_future is not None and batch.actor_future_valid is not None
    start = time.perf_counter()
    out = forward(batch)
    loss = prediction_loss(out["reg"], out["cls"], batch.actor_future, batch.actor_future_valid)
    model.zero_grad(set_to_none=True)
    loss["total"].backward()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reference", action="store_true")
    parser.add_argument("--shards", type=Path, help="shard folder to take the batch from")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    batch = make_batch(args.scenes, shards=args.shards)
    edges = sum(e.shape[0] for e in [*batch.pre, *batch.suc, batch.left, batch.right])
    print(f"batch: {args.scenes} scenes, {batch.num_nodes} nodes, {edges} edges, "
          f"{batch.num_actors} actors; {args.threads} threads")
    model = SSLLanesNet()
    runs: dict[str, Callable[[SceneBatch], dict[str, torch.Tensor]]] = {"fast": model}
    if args.reference:
        runs["reference"] = lambda b: reference_forward(model, b)
    times: dict[str, list[float]] = {name: [] for name in runs}
    for forward in runs.values():  # warm-up
        train_step(model, batch, forward)
    for _ in range(args.repeats):
        for name, forward in runs.items():
            times[name].append(train_step(model, batch, forward))
    for name, ts in times.items():
        print(f"{name:>9} fwd+bwd: median {statistics.median(ts):.3f} s/step "
              f"(min {min(ts):.3f}, max {max(ts):.3f})")
    if args.reference:
        ratios = [r / f for f, r in zip(times["fast"], times["reference"], strict=True)]
        print(f"reference / fast: median {statistics.median(ratios):.2f}x")

    model.eval()
    infer = []
    with torch.no_grad():
        for _ in range(args.repeats + 1):
            start = time.perf_counter()
            model(batch)
            infer.append(time.perf_counter() - start)
    print(f"inference: median {statistics.median(infer[1:]):.3f} s/batch")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"peak RSS: {peak:.2f} GiB")


if __name__ == "__main__":
    main()
