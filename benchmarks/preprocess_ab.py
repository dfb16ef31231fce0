"""A/B preprocessing throughput: this tree against another checkout, in alternating processes.

Each round runs the `preprocess` stage (one worker, in-process) on the train split of a `dense`
synthetic root once per tree, in ABBA order, each in a fresh process that imports that tree's
code (a shim folder on PYTHONPATH maps `ssl_lanes`, `ssl_lanes.pipeline` and `ssl_lanes.train`
onto the tree). One-time costs happen before the clock starts for both trees: the map parse and
pyarrow's pandas import (first `to_numpy`). Per run it prints the stage's own phase figures
(parse, compute, write: ms/scene; `--clock cpu` swaps the stage's clock for the thread's CPU
time, which a busy shared machine disturbs less than wall time), then the medians per tree, the
median of the per-round new/base ratios of ms/scene, KB/scene, and whether both trees wrote
byte-identical shards. Compare the ratios, not the absolute figures.

    git worktree add /tmp/perf-base <commit>
    python benchmarks/preprocess_ab.py --base /tmp/perf-base [--root DIR] [--scenes 300]
        [--rounds 4] [--repeats 2] [--clock wall|cpu]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
PHASES = ("parse", "compute", "write")

# Runs in the child; prints one JSON line per repeat. Uses only APIs both trees have.
CHILD = r"""
import hashlib, json, sys, time, types
from pathlib import Path
from ssl_lanes.params import PreprocessParams
from ssl_lanes.pipeline.argoverse.dataset import ArgoverseDataset
from ssl_lanes.pipeline.preprocess import stage
from ssl_lanes.pipeline.types import City
root, out, repeats, clock = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
if clock == "cpu":  # the stage's phase clock becomes this thread's CPU time
    stage.time = types.SimpleNamespace(perf_counter=time.thread_time)
import pyarrow as pa
ds = ArgoverseDataset(Path(root))
t0 = time.perf_counter()
for city in City:
    ds.city_map(city)
map_s = time.perf_counter() - t0
pa.array([0.0]).to_numpy()  # pyarrow's one-time pandas import, outside both trees' phases
for r in range(repeats):
    rep = stage.preprocess_split(root, "train", PreprocessParams(out=out), workers=1,
                                 progress=False)
    digest = hashlib.sha256()
    for p in sorted((Path(out) / "train").glob("part-*.parquet")):
        digest.update(p.read_bytes())
    print(json.dumps({"scenes": rep.scenes, "phase_s": rep.phase_seconds, "map_s": map_s,
                      "bytes": rep.shard_bytes, "sha": digest.hexdigest()}), flush=True)
"""


def shim(tree: Path, where: Path) -> Path:
    """A folder whose `ssl_lanes` package is `tree`'s, with pipeline/ and train/ mapped in."""
    pkg = where / "ssl_lanes"
    pkg.mkdir(parents=True)
    for entry in (tree / "ssl_lanes").iterdir():
        if entry.name not in ("pipeline", "train", "__pycache__"):
            (pkg / entry.name).symlink_to(entry)
    (pkg / "pipeline").symlink_to(tree / "pipeline")
    (pkg / "train").symlink_to(tree / "train")
    return where


def run(path: Path, root: Path, out: Path, repeats: int, clock: str) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(path), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", CHILD, str(root), str(out), str(repeats), clock],
                         env=env, cwd=out, capture_output=True, text=True, check=False)
    if res.returncode:
        sys.exit(f"child failed ({path}):\n{res.stderr[-3000:]}")
    return [json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]


def per_scene_ms(r: dict) -> dict[str, float]:
    ms = {k: 1e3 * r["phase_s"][k] / r["scenes"] for k in PHASES}
    ms["total"] = sum(ms.values())
    return ms


def line(name: str, ms: dict[str, float], r: dict) -> str:
    return (f"{name:>4}: {1e3 / ms['total']:4.0f} scenes/s/core; ms/scene "
            + ", ".join(f"{k} {v:.3f}" for k, v in ms.items())
            + f"; {r['bytes'] / r['scenes'] / 1e3:.2f} KB/scene")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=True, help="checkout to compare against")
    ap.add_argument("--root", type=Path, default=Path(tempfile.gettempdir()) / "ssl-lanes-dense")
    ap.add_argument("--scenes", type=int, default=300, help="train scenes if --root is generated")
    ap.add_argument("--rounds", type=int, default=4, help="rounds (ABBA order)")
    ap.add_argument("--repeats", type=int, default=2, help="stage runs per process")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="the stage's phase clock: wall time (as it reports) or CPU time")
    args = ap.parse_args()
    if not (args.root / "train").exists():
        from ssl_lanes.pipeline.synth.dataset import generate_dataset

        generate_dataset(args.root, profile="dense", seed=0,
                         counts={"train": args.scenes, "val": 1, "test": 1})
    tmp = Path(tempfile.mkdtemp(prefix="ssl-lanes-ab-"))
    try:
        trees = {"base": shim(args.base.resolve(), tmp / "shim-base"),
                 "new": shim(HERE, tmp / "shim-new")}
        results: dict[str, list[dict]] = {"base": [], "new": []}
        ratios = []
        for i in range(args.rounds):
            got = {}
            for name in ("base", "new") if i % 2 == 0 else ("new", "base"):
                out = tmp / f"out-{name}"
                out.mkdir(exist_ok=True)
                got[name] = run(trees[name], args.root, out, args.repeats, args.clock)
                results[name] += got[name]
                for r in got[name]:
                    print(f"round {i + 1} " + line(name, per_scene_ms(r), r), flush=True)
            ratios.append(statistics.median(per_scene_ms(r)["total"] for r in got["new"])
                          / statistics.median(per_scene_ms(r)["total"] for r in got["base"]))
        print(f"medians ({args.clock} clock, {len(results['base'])} runs per tree):")
        for name, rs in results.items():
            med = {k: statistics.median(per_scene_ms(r)[k] for r in rs) for k in (*PHASES, "total")}
            print("  " + line(name, med, rs[0])
                  + f"; map parse {statistics.median(r['map_s'] for r in rs):.2f} s")
        print(f"new/base ms/scene, median of {len(ratios)} rounds: {statistics.median(ratios):.3f}"
              " (rounds: " + ", ".join(f"{x:.3f}" for x in ratios) + ")")
        shas = {name: {r["sha"] for r in rs} for name, rs in results.items()}
        print(f"shards byte-identical between trees: {shas['base'] == shas['new']}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
