"""Learning curve: validation metrics of one configuration against the length of its schedule.

`ssl-lanes curve run` trains the params' configuration (by default the baseline) for several
schedule lengths S (e.g. 250 / 500 / 1k / 2k / 4k steps) and seeds, evaluates each finished model
on the whole validation split, and appends one record per seed × S to a records file.
`ssl-lanes curve show` renders that file (Markdown, CSV or PNG) with no training.

Each point is a *complete* S-step schedule, learning-rate drop included: an evaluation in the
middle of one long run would score a model that has not had its low-lr phase yet. The schedules
share work exactly: the lr is `train.lr` until step ⌊lr_decay_at · S⌋ and the batch order depends
on (seed, epoch) only, so every S-step run equals the longest run up to that step. Per seed, one
*trunk* run (the longest schedule) is advanced to each branch step ⌊lr_decay_at · S⌋; there its
checkpoint is copied into a *branch* run of S steps, which resumes from it (a resumed run equals
an uninterrupted one, `tests/test_kill.py`) and trains its remaining (1 − lr_decay_at) · S steps
at `train.lr_after`. 250 + 500 + 1k + 2k + 4k steps cost 4,844 steps per seed instead of 7,750.

The work folder keeps the trunk's checkpoint, so a later `curve run` with a longer list of
schedules continues from where the last one stopped; records already present (same seed, steps
and configuration key) are skipped. The configuration key hashes everything that determines the
trained weights except the schedule length and seed (`trainer.fingerprint` with those two fixed),
so records of another configuration or data never mix.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import shutil
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ssl_lanes.errors import ConfigError, DataError
from ssl_lanes.files import atomic_write, atomic_write_json
from ssl_lanes.params import EvaluateParams, Params
from ssl_lanes.user_files import read_versioned_json

from .evaluate import run_evaluate
from .trainer import _load_checkpoint, _Unusable, pick_device, run_fingerprint, run_training

RECORDS_FORMAT = "ssl-lanes-learning-curve"
RECORDS_VERSION = 1
#: The metrics kept per point (evaluate's metrics.json names).
METRICS = ("minADE_1", "minFDE_1", "MR_1", "minADE_6", "minFDE_6", "MR_6", "brier_minFDE_6")
#: The schedule rule: the shortest S whose doubling improves mean minFDE₆ by less than this.
CONVERGED_GAIN = 0.03


def branch_step(steps: int, params: Params) -> int:
    """The last step of an S-step schedule that is still at `train.lr` (see `lr_at`)."""
    return math.floor(params.train.lr_decay_at * steps)


def config_key(params: Params, shards_dir: Path, labels_dir: Path | None) -> str:
    """Fingerprint of the configuration and data, independent of schedule length and seed."""
    fixed = dataclasses.replace(params, train=dataclasses.replace(
        params.train, steps=1, epochs=0.0, seed=0, out="-"))
    return run_fingerprint(fixed, shards_dir, labels_dir)


def git_revision(cwd: str | Path = ".") -> str:
    """`git rev-parse --short HEAD`, with `+dirty` when tracked files differ; `unknown` outside
    a repository."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=cwd, check=True,
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               check=True, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


# ---- records ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CurvePoint:
    """One seed × schedule length: its validation metrics and what it cost."""

    seed: int
    steps: int
    metrics: dict[str, float]
    train_seconds: float  # wall time of the training segments this point added
    trained_steps: int  # optimiser steps those segments ran
    revision: str
    key: str


def read_records(path: str | Path) -> tuple[dict, list[CurvePoint]]:
    """(header, points) of a records file; `DataError` naming the file when it is not one."""
    path = Path(path)
    doc = read_versioned_json(path, RECORDS_FORMAT, RECORDS_VERSION)
    points = []
    fields = {f.name for f in dataclasses.fields(CurvePoint)}
    for i, rec in enumerate(doc.get("points", [])):
        if not isinstance(rec, dict) or set(rec) != fields or not isinstance(rec["metrics"], dict):
            raise DataError(path, f"points[{i}] must have exactly the fields {sorted(fields)}")
        points.append(CurvePoint(**rec))
    header = doc.get("header", {})
    if not isinstance(header, dict):
        raise DataError(path, "header must be a mapping")
    return header, points


def write_records(path: str | Path, header: dict, points: Sequence[CurvePoint]) -> None:
    ordered = sorted(points, key=lambda p: (p.steps, p.seed, p.key))
    atomic_write_json(path, {"format": RECORDS_FORMAT, "version": RECORDS_VERSION,
                             "header": header,
                             "points": [dataclasses.asdict(p) for p in ordered]})


# ---- running ------------------------------------------------------------------------------------


def _with_schedule(params: Params, steps: int, seed: int, out: Path) -> Params:
    return dataclasses.replace(params, train=dataclasses.replace(
        params.train, steps=steps, epochs=0.0, seed=seed, out=str(out)))


def _branch_checkpoint(trunk_ckpt: Path, dest: Path, branch: Params, shards_dir: Path,
                       labels_dir: Path | None, at: int) -> None:
    """Copy the trunk's checkpoint at step `at` to `dest`, re-keyed for the branch's schedule
    (everything but `train.steps` is the same, so the state is the branch's own at `at`)."""
    try:
        ckpt = _load_checkpoint(trunk_ckpt)
    except _Unusable as exc:
        raise DataError(trunk_ckpt, str(exc)) from None
    if ckpt["step"] != at:
        raise DataError(trunk_ckpt, f"holds step {ckpt['step']}, the branch needs step {at}: "
                        "remove the curve's work folder to start over")
    ckpt["fingerprint"] = run_fingerprint(branch, shards_dir, labels_dir)
    dest.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(dest, lambda f: torch.save(ckpt, f))


def _adopt_trunk(folder: Path, trunk: Params, shards_dir: Path, labels_dir: Path | None,
                 key: str) -> None:
    """Let a trunk checkpoint written for another longest schedule (an earlier `curve run`
    with fewer schedules) continue under this one: re-keyed when it holds the same configuration
    and is not past this trunk's last full-lr step, so its state is this trunk's own."""
    ckpt_path, marker = folder / "checkpoints" / "last.pt", folder / "trunk.json"
    steps = trunk.train.steps
    if ckpt_path.exists() and marker.exists():
        old = json.loads(marker.read_text())
        if old.get("key") == key and old.get("steps") != steps:
            try:
                ckpt = _load_checkpoint(ckpt_path)
            except _Unusable:
                ckpt = None
            if ckpt is not None and ckpt["step"] <= branch_step(steps, trunk):
                ckpt["fingerprint"] = run_fingerprint(trunk, shards_dir, labels_dir)
                atomic_write(ckpt_path, lambda f: torch.save(ckpt, f))
    atomic_write_json(marker, {"key": key, "steps": steps})


def run_curve(params: Params, shards_dir: str | Path, labels_dir: str | Path | None,
              schedules: Sequence[int], seeds: Sequence[int], work: str | Path,
              records_path: str | Path, progress: bool = True) -> list[CurvePoint]:
    """Train and evaluate every missing seed × schedule, shortest schedules first (a curve level
    is complete for all seeds before the next starts); the records file is rewritten after each
    point, so an interrupted run loses at most the point in progress."""
    shards_dir, work = Path(shards_dir), Path(work)
    labels = Path(labels_dir) if labels_dir is not None else None
    if sorted(set(schedules)) != sorted(schedules) or min(schedules) < 1:
        raise ConfigError("curve: schedules must be distinct step counts >= 1")
    if not (shards_dir / "train").is_dir() or not (shards_dir / "val").is_dir():
        raise DataError(shards_dir, "needs train/ and val/ shards: run `dvc repro maneuvers`")
    schedules, longest = sorted(schedules), max(schedules)
    key = config_key(params, shards_dir, labels)
    revision = git_revision()
    header = {"pretext": params.pretext_name, "batch_size": params.train.batch_size,
              "lr": params.train.lr, "lr_after": params.train.lr_after,
              "lr_decay_at": params.train.lr_decay_at, "data": str(shards_dir),
              "device": pick_device(params.train.device).type}
    points: list[CurvePoint] = []
    if Path(records_path).exists():
        old_header, points = read_records(records_path)
        header = {**old_header, **header}
    done = {(p.seed, p.steps, p.key) for p in points}
    for steps in schedules:
        for seed in seeds:
            if (seed, steps, key) in done:
                continue
            seed_dir = work / f"seed-{seed}"
            trunk = _with_schedule(params, longest, seed, seed_dir / "trunk")
            at = branch_step(steps, params)
            started = time.perf_counter()
            trained = 0
            _adopt_trunk(seed_dir / "trunk", trunk, shards_dir, labels, key)
            if steps == longest:
                summary = run_training(trunk, shards_dir, labels, seed_dir / "trunk" / "live",
                                       progress=progress)
                trained += summary.steps - summary.resumed_from
                model = Path(summary.model_path)
            else:
                summary = run_training(trunk, shards_dir, labels, seed_dir / "trunk" / "live",
                                       max_steps=at, progress=progress) if at > 0 else None
                trained += summary.steps - summary.resumed_from if summary else 0
                branch_dir = seed_dir / f"steps-{steps}"
                branch = _with_schedule(params, steps, seed, branch_dir)
                if at > 0:
                    _branch_checkpoint(seed_dir / "trunk" / "checkpoints" / "last.pt",
                                       branch_dir / "checkpoints" / "last.pt", branch,
                                       shards_dir, labels, at)
                summary = run_training(branch, shards_dir, labels, branch_dir / "live",
                                       progress=progress)
                trained += summary.steps - summary.resumed_from
                model = Path(summary.model_path)
            seconds = time.perf_counter() - started
            ev = EvaluateParams(out=str(model.parent / "evaluate"), figure_scenes=1)
            metrics = run_evaluate(model, shards_dir / "val", ev,
                                   device=pick_device(params.train.device)).metrics
            point = CurvePoint(seed=seed, steps=steps,
                               metrics={m: float(metrics[m]) for m in METRICS},
                               train_seconds=round(seconds, 1), trained_steps=trained,
                               revision=revision, key=key)
            points.append(point)
            done.add((seed, steps, key))
            write_records(records_path, header, points)
            if progress:
                print(f"curve: seed {seed}, {steps} steps: minFDE_6 "
                      f"{point.metrics['minFDE_6']:.3f}, MR_6 {point.metrics['MR_6']:.3f} "
                      f"({trained} steps in {seconds:.0f} s)", flush=True)
    return points


# ---- summary and rendering ----------------------------------------------------------------------


@dataclass(frozen=True)
class Level:
    steps: int
    seeds: tuple[int, ...]
    mean: dict[str, float]
    std: dict[str, float]  # sample std over seeds (0 with one seed)
    gain: float | None  # relative minFDE₆ improvement from the previous level (if it is 2x)


def levels(points: Sequence[CurvePoint]) -> list[Level]:
    """Per schedule length: mean and sample std over its seeds, and the relative minFDE₆ gain
    over the next shorter length when that is exactly half (a doubling)."""
    out: list[Level] = []
    for steps in sorted({p.steps for p in points}):
        pts = sorted((p for p in points if p.steps == steps), key=lambda p: p.seed)
        vals = {m: np.array([p.metrics[m] for p in pts]) for m in METRICS}
        mean = {m: float(v.mean()) for m, v in vals.items()}
        std = {m: float(v.std(ddof=1)) if len(v) > 1 else 0.0 for m, v in vals.items()}
        gain = None
        if out and out[-1].steps * 2 == steps:
            prev = out[-1].mean["minFDE_6"]
            gain = (prev - mean["minFDE_6"]) / prev
        out.append(Level(steps, tuple(p.seed for p in pts), mean, std, gain))
    return out


def chosen_schedule(lv: Sequence[Level]) -> Level | None:
    """The shortest level whose doubling improves minFDE₆ by less than `CONVERGED_GAIN`."""
    for a, b in zip(lv, lv[1:], strict=False):
        if b.gain is not None and b.gain < CONVERGED_GAIN:
            return a
    return None


def detectable_effect(std: float, n: int, power: float = 0.8, level: float = 0.95
                      ) -> tuple[float, float]:
    """(95 % interval half-width, minimum detectable effect at `power`) of a paired difference
    over `n` seeds, taking the difference's std as √2 · `std` (two independent runs; pairing by
    seed can only lower it)."""
    from scipy import stats

    sd = math.sqrt(2.0) * std
    t_a = float(stats.t.ppf(0.5 + level / 2, n - 1))
    t_b = float(stats.t.ppf(power, n - 1))
    return t_a * sd / math.sqrt(n), (t_a + t_b) * sd / math.sqrt(n)


def render_csv(points: Sequence[CurvePoint]) -> str:
    lines = ["steps,seed," + ",".join(METRICS) + ",train_seconds,trained_steps,revision"]
    for p in sorted(points, key=lambda p: (p.steps, p.seed)):
        lines.append(f"{p.steps},{p.seed}," + ",".join(f"{p.metrics[m]:.6f}" for m in METRICS)
                     + f",{p.train_seconds},{p.trained_steps},{p.revision}")
    return "\n".join(lines) + "\n"


def render_md(header: dict, points: Sequence[CurvePoint]) -> str:
    lv = levels(points)
    revisions = sorted({p.revision for p in points})
    out = [f"Pretext `{header.get('pretext', '?')}`, batch {header.get('batch_size', '?')}, "
           f"lr {header.get('lr', '?')} → {header.get('lr_after', '?')} after "
           f"{header.get('lr_decay_at', '?')} of each schedule; device "
           f"{header.get('device', '?')}; revision {', '.join(revisions)}.", "",
           "| steps | seeds | minFDE₆ (m) | MR₆ | minADE₆ (m) | minFDE₁ (m) | Δ minFDE₆ vs half |",
           "|---|---|---|---|---|---|---|"]
    for v in lv:
        gain = "" if v.gain is None else f"{-100 * v.gain:+.1f} %"
        out.append(f"| {v.steps:,} | {len(v.seeds)} | {v.mean['minFDE_6']:.3f} ± "
                   f"{v.std['minFDE_6']:.3f} | {v.mean['MR_6']:.3f} ± {v.std['MR_6']:.3f} | "
                   f"{v.mean['minADE_6']:.3f} ± {v.std['minADE_6']:.3f} | "
                   f"{v.mean['minFDE_1']:.3f} ± {v.std['minFDE_1']:.3f} | {gain} |")
    out += ["", "Mean ± sample std over seeds. Δ: change of the mean minFDE₆ from the schedule "
            "of half the length.", ""]
    pick = chosen_schedule(lv)
    if pick is None:
        out.append(f"**Schedule:** not settled yet: no doubling so far improves minFDE₆ by "
                   f"less than {100 * CONVERGED_GAIN:.0f} %.")
        basis = lv[-1] if lv else None
    else:
        out.append(f"**Schedule:** {pick.steps:,} steps, the shortest whose doubling improves "
                   f"minFDE₆ by less than {100 * CONVERGED_GAIN:.0f} %.")
        basis = pick
    if basis is not None and len(basis.seeds) > 1:
        s = basis.std["minFDE_6"]
        rows = [f"At {basis.steps:,} steps the seed std of minFDE₆ is {s:.3f} m. For a paired "
                "row − reference difference (std taken as √2 × that):", "",
                "| seeds | 95 % interval half-width (m) | detectable at 80 % power (m) |",
                "|---|---|---|"]
        for n in (3, 5):
            half, mde = detectable_effect(s, n)
            rows.append(f"| {n} | {half:.3f} | {mde:.3f} |")
        out += [""] + rows
    out += ["", "Per seed:", "", "| steps | seed | minFDE₆ | MR₆ | minADE₆ | minFDE₁ | "
            "train s (steps) |", "|---|---|---|---|---|---|---|"]
    for p in sorted(points, key=lambda p: (p.steps, p.seed)):
        m = p.metrics
        out.append(f"| {p.steps:,} | {p.seed} | {m['minFDE_6']:.4f} | {m['MR_6']:.4f} | "
                   f"{m['minADE_6']:.4f} | {m['minFDE_1']:.4f} | {p.train_seconds:.0f} "
                   f"({p.trained_steps}) |")
    return "\n".join(out) + "\n"


def render_png(header: dict, points: Sequence[CurvePoint], dpi: int = 120) -> bytes:
    """minFDE₆ and MR₆ against schedule length (log₂ axis): each seed's point and the mean line;
    deterministic bytes."""
    from matplotlib.figure import Figure

    lv = levels(points)
    fig = Figure(figsize=(9.0, 3.6), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, metric, label in zip(axes, ("minFDE_6", "MR_6"), ("minFDE₆ (m)", "MR₆"),
                                 strict=True):
        xs = [p.steps for p in points]
        ax.plot(xs, [p.metrics[metric] for p in points], "o", color="#7f7f7f", markersize=4,
                alpha=0.8, label="one seed")
        ax.plot([v.steps for v in lv], [v.mean[metric] for v in lv], "-o", color="#1f4e8c",
                linewidth=2, markersize=5, label="mean over seeds")
        ax.set_xscale("log", base=2)
        ax.set_xticks([v.steps for v in lv], [f"{v.steps:,}" for v in lv])
        ax.set_xlabel(f"training steps × {header.get('batch_size', '?')} scenes")
        ax.set_ylabel(label)
        ax.grid(color="#e5e5e5", linewidth=0.6)
    axes[0].legend(fontsize=8)
    pick = chosen_schedule(lv)
    if pick is not None:
        for ax in axes:
            ax.axvline(pick.steps, color="#444444", linestyle="--", linewidth=0.8)
    fig.suptitle(f"Learning curve, pretext {header.get('pretext', '?')}: validation metrics "
                 "after complete schedules of each length", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def remove_work(work: str | Path) -> None:
    shutil.rmtree(work, ignore_errors=True)


__all__ = ["CurvePoint", "branch_step", "chosen_schedule", "detectable_effect", "levels",
           "read_records", "render_csv", "render_md", "render_png", "run_curve",
           "write_records"]
