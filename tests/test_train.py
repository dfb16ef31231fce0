"""Training: resume from checkpoints (in-process and after SIGKILL) and 2-process DDP on gloo."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml

from ssl_lanes.params import Params, TrainParams
from ssl_lanes.testing import synthetic_shards
from ssl_lanes.train.predict import load_model
from ssl_lanes.train.trainer import run_training

# Real training runs, in process and as subprocesses (SIGKILL, 2-process DDP): ~90 s on 2 cores.
pytestmark = pytest.mark.slow


def build(root: Path, train: int, val: int) -> Path:
    return synthetic_shards(root / "raw", root / "shards", seed=11,
                            counts={"train": train, "val": val, "test": 2})


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(tmp_path_factory.mktemp("train"), train=24, val=6)


def params(out: Path, **train: object) -> Params:
    base = dict(out=str(out), steps=5, batch_size=8, checkpoint_every=2, log_every=1,
                num_workers=0, threads=1)
    base.update(train)
    return Params(pretext="mask", train=TrainParams(**base))


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_model(path).state_dict()


def assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], atol: float) -> None:
    assert a.keys() == b.keys()
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    assert worst <= atol, worst


def test_stop_and_resume_equals_straight_run(shards: Path, tmp_path: Path) -> None:
    straight = run_training(params(tmp_path / "a"), shards, None, tmp_path / "live_a",
                            progress=False)
    assert straight.steps == 5 and straight.resumed_from == 0
    first = run_training(params(tmp_path / "b"), shards, None, tmp_path / "live_b",
                         max_steps=3, progress=False)
    assert first.steps == 3
    resumed = run_training(params(tmp_path / "b"), shards, None, tmp_path / "live_b",
                           progress=False)
    assert resumed.resumed_from == 3 and resumed.steps == 5
    assert_same(weights(tmp_path / "a/model.pt"), weights(tmp_path / "b/model.pt"), 1e-6)
    metrics = json.loads((tmp_path / "live_b/metrics.json").read_text())
    assert metrics["step"] == 5 and "minFDE_6" in metrics["val"]


def test_changed_config_does_not_resume(shards: Path, tmp_path: Path) -> None:
    run_training(params(tmp_path), shards, None, tmp_path / "live", max_steps=2, progress=False)
    other = dataclasses.replace(params(tmp_path), pretext="d2i")
    assert run_training(other, shards, None, tmp_path / "live", progress=False).resumed_from == 0


def _cli_params(path: Path, shards: Path, out: Path, **train: object) -> Path:
    p = {"preprocess": {"out": str(shards)}, "maneuver_labels": {"out": str(out / "none")},
         "pretext": "none",
         "train": {"out": str(out), "batch_size": 4, "log_every": 1, "num_workers": 0,
                   "threads": 1, **train}}
    path.write_text(yaml.safe_dump(p))
    return path


def test_killed_training_resumes_from_last_checkpoint(shards: Path, tmp_path: Path) -> None:
    cfg = _cli_params(tmp_path / "p.yaml", shards, tmp_path / "run", steps=60,
                      checkpoint_every=2)
    cmd = [sys.executable, "-m", "ssl_lanes.cli", "--params", str(cfg), "train",
           "--results", str(tmp_path / "live")]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "run/checkpoints/last.pt"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if ckpt.exists() and torch.load(ckpt, weights_only=True)["step"] >= 4:
            break
        time.sleep(0.1)
    assert proc.poll() is None, "training ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    step = torch.load(ckpt, weights_only=True)["step"]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    summary = json.loads(res.stdout.split("train: ", 1)[1])
    assert summary["resumed_from"] == step >= 4 and summary["steps"] == 60


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed missing")
def test_two_gloo_processes_match_one(tmp_path: Path) -> None:
    """Same global batch (8 scenes = the whole split, so both runs see the same scenes at every
    step): 2 processes × 4 scenes reach the weights of 1 process × 8 scenes."""
    shards = build(tmp_path / "data", train=8, val=2)
    runs = {}
    for world, batch in ((1, 8), (2, 4)):
        out = tmp_path / f"w{world}"
        cfg = _cli_params(tmp_path / f"w{world}.yaml", shards, out, steps=3,
                          checkpoint_every=100, batch_size=batch)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc_per_node={world}", "-m", "ssl_lanes.cli", "--params", str(cfg),
               "train", "--results", str(tmp_path / f"live{world}")]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                             env=env)
        assert res.returncode == 0, res.stderr[-3000:]
        runs[world] = weights(out / "model.pt")
    diffs = torch.cat([(runs[1][k] - runs[2][k]).abs().flatten() for k in runs[1]])
    # The losses are normalised globally, so the gradients agree to float rounding. Adam divides
    # by sqrt(v): where a true gradient is ~0 (the score bias: the max-margin loss is invariant to
    # shifting all scores) rounding noise becomes a ±lr step, hence the bound on the maximum.
    assert float(torch.quantile(diffs[::7], 0.999)) < 1e-5
    assert float(diffs.max()) <= 3 * 2 * 1e-3
