"""Is CPU training bit-reproducible, and what does making it so cost?

    python benchmarks/determinism.py [--scenes 8] [--steps 4] [--repeats 3]

For each setting (intra-op threads 1 / 2 × `MKL_CBWR` unset / `COMPATIBLE` / `AUTO,STRICT`) a
fresh process builds the seeded model `--repeats` times, trains it `--steps` Adam steps on the
same random Argoverse-sized batch each time, and hashes the final weights. Prints, per setting,
the number of distinct weight hashes within the process, whether they equal those of a second
process with the same setting, the largest relative weight difference between repeats, and the
median step time. The batch and the seeds are fixed, so any difference is the arithmetic's.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _child(scenes: int, steps: int, repeats: int, threads: int) -> dict:
    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from model_step import make_batch

    from ssl_lanes.train.losses import prediction_loss
    from ssl_lanes.train.model import SSLLanesNet

    torch.set_num_threads(threads)
    batch = make_batch(scenes, seed=0)
    hashes, weights, times = [], [], []
    for _ in range(repeats):
        torch.manual_seed(0)
        model = SSLLanesNet()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        for _ in range(steps):
            start = time.perf_counter()
            out = model(batch)
            loss = prediction_loss(out["reg"], out["cls"], batch.actor_future,
                                   batch.actor_future_valid)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - start)
        flat = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
        hashes.append(hashlib.sha256(flat.numpy().tobytes()).hexdigest()[:16])
        weights.append(flat)
    diff = max(float((w - weights[0]).abs().max() / weights[0].abs().max())
               for w in weights)
    return {"hashes": hashes, "max_rel_diff": diff, "step_s": statistics.median(times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)  # threads, in the child
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(_child(args.scenes, args.steps, args.repeats, args.child)))
        return
    print(f"{args.scenes} random scenes, {args.steps} Adam steps, {args.repeats} repeats per "
          "process, 2 processes per setting")
    print(f"{'threads':>7} {'MKL_CBWR':>12} {'distinct':>8} {'same across':>11} "
          f"{'max rel diff':>12} {'step s':>7}")
    for threads in (1, 2):
        for cbwr in (None, "COMPATIBLE", "AUTO,STRICT"):
            env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
            if cbwr:
                env["MKL_CBWR"] = cbwr
            runs = []
            for _ in range(2):
                res = subprocess.run([sys.executable, __file__, "--child", str(threads),
                                      "--scenes", str(args.scenes), "--steps", str(args.steps),
                                      "--repeats", str(args.repeats)], env=env, check=True,
                                     capture_output=True, text=True)
                runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
            distinct = len(set(runs[0]["hashes"]))
            across = set(runs[0]["hashes"]) == set(runs[1]["hashes"]) and distinct == 1
            print(f"{threads:>7} {cbwr or 'unset':>12} {distinct:>8} {str(across):>11} "
                  f"{max(r['max_rel_diff'] for r in runs):>12.2e} "
                  f"{statistics.median([runs[0]['step_s'], runs[1]['step_s']]):>7.3f}",
                  flush=True)


if __name__ == "__main__":
    main()
