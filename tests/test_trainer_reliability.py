"""Training stage reliability: checkpoints are data, debris of killed saves, a diverging loss,
independent logging / validation / checkpoint cadences, content fingerprints, noise-free
training-time validation."""

from __future__ import annotations

import ast
import builtins
import csv
import dataclasses
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import torch
import yaml

import ssl_lanes.train.trainer as trainer
from ssl_lanes import cli
from ssl_lanes.params import EvaluateParams, Params, TrainParams
from ssl_lanes.testing import synthetic_shards
from ssl_lanes.train.predict import load_model
from ssl_lanes.train.trainer import TrainingDiverged, fingerprint, run_training

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reliability")
    return synthetic_shards(root / "raw", root / "shards", seed=5,
                            counts={"train": 16, "val": 4, "test": 2})


def params(out: Path, pretext: str = "mask", evaluate: EvaluateParams | None = None,
           **train: object) -> Params:
    base = dict(out=str(out), steps=2, batch_size=8, checkpoint_every=1, log_every=1,
                num_workers=0, threads=1)
    base.update(train)
    return Params(pretext=pretext, train=TrainParams(**base),
                  evaluate=evaluate or EvaluateParams())


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_model(path).state_dict()


def same_weights(a: Path, b: Path) -> bool:
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.fixture(scope="module")
def straight(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-step run from scratch (its model.pt is the reference for "started over")."""
    out = tmp_path_factory.mktemp("straight")
    run_training(params(out / "run"), shards, None, out / "live", progress=False)
    return out / "run"


# ---- 1. checkpoints are data -------------------------------------------------------------------


class _Planted:
    """Unpickling this calls builtins.open(marker, "w"): a file appears iff code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple:
        return (builtins.open, (self.marker, "w"))


def _plant(kind: str, path: Path, good: Path, marker: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        data = good.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        path.write_bytes(b"\x00not a checkpoint\xff" * 50)
    elif kind == "torch-list":
        torch.save([1, 2, 3], path)
    elif kind == "pickled-list":
        path.write_bytes(pickle.dumps([1, 2, 3]))
    elif kind == "torch-reduce":
        torch.save({"fingerprint": "x", "payload": _Planted(marker)}, path)
    elif kind == "pickle-reduce":
        path.write_bytes(pickle.dumps(_Planted(marker)))
    elif kind == "wrong-shapes":  # right format and fingerprint, state of another model
        ckpt = torch.load(good, map_location="cpu", weights_only=True)
        name = next(iter(ckpt["model"]))
        ckpt["model"][name] = torch.zeros(3, 3, 3)
        torch.save(ckpt, path)
    elif kind == "bad-rng":  # loads into the model, fails at the RNG states
        ckpt = torch.load(good, map_location="cpu", weights_only=True)
        ckpt["rng"]["numpy"]["keys"] = torch.zeros(5, dtype=torch.int64)
        torch.save(ckpt, path)
    else:
        raise AssertionError(kind)


@pytest.fixture(scope="module")
def good_checkpoint(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid step-1 checkpoint of the run `params(out)` describes (same fingerprint)."""
    out = tmp_path_factory.mktemp("good")
    run_training(params(out / "run"), shards, None, out / "live", max_steps=1, progress=False)
    return out / "run/checkpoints/last.pt"


@pytest.mark.parametrize("kind", ["empty", "truncated", "garbage", "torch-list", "pickled-list",
                                  "torch-reduce", "pickle-reduce", "wrong-shapes", "bad-rng"])
def test_unusable_checkpoint_warns_once_and_starts_over(
        kind: str, shards: Path, straight: Path, good_checkpoint: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    ckpt = out / "checkpoints/last.pt"
    marker = tmp_path / "code-ran"
    _plant(kind, ckpt, good_checkpoint, marker)
    capsys.readouterr()
    summary = run_training(params(out), shards, None, tmp_path / "live", progress=False)
    err = capsys.readouterr().err
    assert not marker.exists(), "loading the checkpoint executed code"
    assert summary.resumed_from == 0 and summary.steps == 2
    lines = [line for line in err.splitlines() if "warning" in line]
    assert len(lines) == 1, err
    assert str(ckpt) in lines[0] and "starting over" in lines[0], lines[0]
    assert "Traceback" not in err
    # started over = exactly the run from scratch (model and RNGs re-initialised)
    assert same_weights(out / "model.pt", straight / "model.pt")
    # and the checkpoint it wrote is valid data again
    assert torch.load(ckpt, weights_only=True)["step"] == 2


def test_planted_pickle_would_run_without_weights_only(tmp_path: Path) -> None:
    """The oracle of the test above: the planted file does run code when loaded unsafely."""
    marker = tmp_path / "code-ran"
    path = tmp_path / "last.pt"
    _plant("torch-reduce", path, path, marker)
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_checkpoint_from_other_config_gives_a_note_not_a_warning(
        shards: Path, good_checkpoint: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    shutil.copy(good_checkpoint, out / "checkpoints/last.pt")
    capsys.readouterr()
    summary = run_training(params(out, lr=5e-4), shards, None, tmp_path / "live", progress=False)
    err = capsys.readouterr().err
    assert summary.resumed_from == 0
    assert "warning" not in err and "another configuration" in err


def test_valid_checkpoint_resumes_silently(shards: Path, straight: Path, good_checkpoint: Path,
                                           tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    shutil.copy(good_checkpoint, out / "checkpoints/last.pt")
    capsys.readouterr()
    summary = run_training(params(out), shards, None, tmp_path / "live", progress=False)
    assert summary.resumed_from == 1 and summary.steps == 2
    assert capsys.readouterr().err == ""
    assert same_weights(out / "model.pt", straight / "model.pt")


def _torch_load_calls(tree: ast.AST) -> list[ast.Call]:
    """Calls of torch.load(...) / load(...) imported from torch, in one module."""
    from_torch = {alias.asname or alias.name for node in ast.walk(tree)
                  if isinstance(node, ast.ImportFrom) and node.module == "torch"
                  for alias in node.names if alias.name == "load"}
    calls = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if (isinstance(f, ast.Attribute) and f.attr == "load" and isinstance(f.value, ast.Name)
                and f.value.id == "torch") or (isinstance(f, ast.Name) and f.id in from_torch):
            calls.append(node)
    return calls


def _weights_only_true(call: ast.Call) -> bool:
    return any(k.arg == "weights_only" and isinstance(k.value, ast.Constant)
               and k.value.value is True for k in call.keywords)


def test_the_scanner_sees_unsafe_loads() -> None:
    tree = ast.parse("import torch\nfrom torch import load as L\ntorch.load(p)\n"
                     "torch.load(p, weights_only=False)\nL(p)\ntorch.load(p, weights_only=True)\n")
    assert [_weights_only_true(c) for c in _torch_load_calls(tree)] == [False, False, False, True]


def test_every_torch_load_outside_tests_is_weights_only() -> None:
    skip = {"tests", ".git", ".venv", "venv", "build", "node_modules", ".dvc"}
    files = [p for p in REPO.rglob("*.py")
             if not skip & set(p.relative_to(REPO).parts[:-1])
             and not any(part.startswith(".") for part in p.relative_to(REPO).parts[:-1])]
    assert any(p.name == "trainer.py" for p in files)
    unsafe = [f"{p.relative_to(REPO)}:{c.lineno}" for p in files
              for c in _torch_load_calls(ast.parse(p.read_text(), str(p)))
              if not _weights_only_true(c)]
    assert unsafe == []


# ---- 2. debris of killed saves -----------------------------------------------------------------


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_debris_of_dead_writers_is_removed_at_start(shards: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    dead, live = _dead_pid(), os.getppid()
    debris = [out / f"checkpoints/.last.pt.{dead}.{uuid.uuid4().hex}.tmp",
              out / f".model.pt.{dead}.{uuid.uuid4().hex}.tmp"]
    kept = [out / f"checkpoints/.last.pt.{live}.{uuid.uuid4().hex}.tmp",  # a live writer's
            out / "checkpoints/notes.txt", out / ".model.pt.tmp"]
    for p in debris + kept:
        p.write_bytes(b"partial")
    run_training(params(out), shards, None, tmp_path / "live", progress=False)
    assert [p for p in debris if p.exists()] == []
    assert all(p.exists() for p in kept)


# ---- 3. non-finite loss ------------------------------------------------------------------------


def _nan_from_call(n: int):
    """prediction_loss whose total becomes NaN from its n-th call on."""
    real = trainer.prediction_loss
    calls = {"n": 0}

    def patched(*args, **kw):
        out = real(*args, **kw)
        calls["n"] += 1
        if calls["n"] >= n:
            out["total"] = out["total"] * float("nan")
        return out

    return patched


def test_nan_loss_stops_with_the_step(shards: Path, tmp_path: Path,
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(trainer, "prediction_loss", _nan_from_call(3))
    out = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=r"step 3\b.*nan"):
        run_training(params(out, steps=5), shards, None, tmp_path / "live", progress=False)
    assert not (out / "model.pt").exists()
    # the weights of the NaN step were never applied: the checkpoint is step 2's and finite
    ckpt = torch.load(out / "checkpoints/last.pt", weights_only=True)
    assert ckpt["step"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())


def _without_bar(stderr: str) -> list[str]:
    """stderr lines, less tqdm's progress bar redraws."""
    bar = re.compile(r"\| *\d+/\d+ \[")
    return [line for line in stderr.splitlines() if line.strip() and not bar.search(line)]


def _cli_params(path: Path, shards: Path, out: Path, **train: object) -> Path:
    p = {"preprocess": {"out": str(shards)}, "maneuver_labels": {"out": str(out / "none")},
         "pretext": "none",
         "train": {"out": str(out), "batch_size": 4, "log_every": 1, "num_workers": 0,
                   "threads": 1, "checkpoint_every": 1, **train}}
    path.write_text(yaml.safe_dump(p))
    return path


def test_cli_reports_inf_loss_in_one_line(shards: Path, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    real = trainer.prediction_loss

    def inf_loss(*args, **kw):
        out = real(*args, **kw)
        out["total"] = out["total"] + float("inf")
        return out

    monkeypatch.setattr(trainer, "prediction_loss", inf_loss)
    cfg = _cli_params(tmp_path / "p.yaml", shards, tmp_path / "run", steps=3)
    capsys.readouterr()
    rc = cli.main(["--params", str(cfg), "train", "--results", str(tmp_path / "live")])
    lines = _without_bar(capsys.readouterr().err)
    assert rc != 0
    assert len(lines) == 1 and lines[0].startswith("ssl-lanes train: error:"), lines
    assert "step 1 " in lines[0] and "inf" in lines[0]
    assert not (tmp_path / "run/model.pt").exists()


def test_cli_planted_checkpoint_gives_one_line(shards: Path, tmp_path: Path) -> None:
    """As a user sees it: a fresh process, torch's own warnings included, stderr is one line."""
    marker = tmp_path / "code-ran"
    ckpt = tmp_path / "run/checkpoints/last.pt"
    _plant("pickle-reduce", ckpt, ckpt, marker)
    cfg = _cli_params(tmp_path / "p.yaml", shards, tmp_path / "run", steps=1)
    res = subprocess.run([sys.executable, "-m", "ssl_lanes.cli", "--params", str(cfg), "train",
                          "--results", str(tmp_path / "live")], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = _without_bar(res.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"train: warning: {ckpt}: "), lines
    assert not marker.exists()


_DDP_NAN = """
import os, sys
import ssl_lanes.train.trainer as trainer
from ssl_lanes import cli
real, calls = trainer.prediction_loss, [0]
def patched(*args, **kw):
    out = real(*args, **kw)
    calls[0] += 1
    if os.environ["RANK"] == "1" and calls[0] >= 2:  # several processes: the terms are used
        out["reg"] = out["reg"] * float("nan")
    return out
trainer.prediction_loss = patched
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.slow  # two gloo processes
@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed missing")
def test_nan_on_one_rank_stops_every_rank(shards: Path, tmp_path: Path) -> None:
    script = tmp_path / "nan_rank1.py"
    script.write_text(_DDP_NAN)
    cfg = _cli_params(tmp_path / "p.yaml", shards, tmp_path / "run", steps=4)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(script), "--params", str(cfg), "train", "--results", str(tmp_path / "live")]
    res = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode != 0
    errors = [line for line in res.stderr.splitlines() if "ssl-lanes train: error:" in line]
    assert len(errors) == 2 and all("step 2" in line for line in errors), res.stderr[-3000:]
    assert "trainer.py" not in res.stderr  # torchrun's own traceback only, none from a rank
    assert not (tmp_path / "run/model.pt").exists()


# ---- 4. independent cadences -------------------------------------------------------------------


def _steps(tsv: Path) -> list[int]:
    with tsv.open(newline="") as f:
        return [int(row["step"]) for row in csv.DictReader(f, delimiter="\t")]


def test_log_and_val_cadences_are_independent(shards: Path, tmp_path: Path) -> None:
    live = tmp_path / "live"
    run_training(params(tmp_path / "run", steps=7, log_every=2, val_every=3, checkpoint_every=4),
                 shards, None, live, progress=False)
    plots = live / "plots/metrics"
    assert _steps(plots / "val/minFDE_6.tsv") == [3, 6, 7]
    assert _steps(plots / "train/loss.tsv") == [2, 4, 6, 7]
    assert _steps(plots / "train/lr.tsv") == [2, 4, 6, 7]
    metrics = json.loads((live / "metrics.json").read_text())
    assert metrics["step"] == 7 and "minFDE_6" in metrics["val"]


def test_zero_cadences_mean_only_at_the_end(shards: Path, tmp_path: Path) -> None:
    live = tmp_path / "live"
    run_training(params(tmp_path / "run", steps=3, log_every=0, val_every=0, checkpoint_every=0),
                 shards, None, live, progress=False)
    assert _steps(live / "plots/metrics/val/minFDE_6.tsv") == [3]
    assert _steps(live / "plots/metrics/train/loss.tsv") == [3]
    assert torch.load(tmp_path / "run/checkpoints/last.pt", weights_only=True)["step"] == 3


# ---- 5. content fingerprint --------------------------------------------------------------------


def _flip_middle_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_fingerprint_hashes_content_not_names_and_sizes(shards: Path, tmp_path: Path) -> None:
    p = params(tmp_path)
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(shards, a)
    shutil.copytree(shards, b)
    assert fingerprint(p, a, None) == fingerprint(p, b, None) == fingerprint(p, shards, None)
    part = sorted((b / "train").glob("part-*.parquet"))[0]
    size = part.stat().st_size
    _flip_middle_byte(part)
    assert part.stat().st_size == size
    assert fingerprint(p, a, None) != fingerprint(p, b, None)


def test_fingerprint_covers_the_maneuver_labels(shards: Path, tmp_path: Path) -> None:
    p = params(tmp_path, pretext="maneuver")
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "train.parquet").write_bytes(b"0123456789")
    before = fingerprint(p, shards, labels)
    (labels / "train.parquet").write_bytes(b"0123456780")
    assert fingerprint(p, shards, labels) != before


def test_fingerprint_ignores_runtime_fields(shards: Path, tmp_path: Path) -> None:
    a = params(tmp_path, log_every=3, num_workers=0)
    b = params(tmp_path / "elsewhere", log_every=7, num_workers=2, val_every=5)
    assert fingerprint(a, shards, None) == fingerprint(b, shards, None)
    assert fingerprint(a, shards, None) != fingerprint(params(tmp_path, seed=1), shards, None)


# ---- 6. training-time validation --------------------------------------------------------------


def test_training_validation_is_noise_free_and_ignores_evaluate(shards: Path,
                                                                tmp_path: Path) -> None:
    noisy = EvaluateParams(noise_sigma=25.0, noise_prob=1.0, noise_target="agents")
    val = {}
    for name, ev in (("clean", EvaluateParams()), ("noisy", noisy)):
        run_training(params(tmp_path / name, steps=1, evaluate=ev), shards, None,
                     tmp_path / f"live_{name}", progress=False)
        val[name] = json.loads((tmp_path / f"live_{name}/metrics.json").read_text())["val"]
    assert val["clean"] and val["clean"] == val["noisy"]
    # train never reads the evaluate section at all
    p = dataclasses.replace(params(tmp_path / "none", steps=1), evaluate=None)
    run_training(p, shards, None, tmp_path / "live_none", progress=False)
    assert json.loads((tmp_path / "live_none/metrics.json").read_text())["val"] == val["clean"]
