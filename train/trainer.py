"""The `train` stage: SSL-Lanes baseline + one pretext task, from the shards.

Read `run_training` top to bottom: `_setup` builds data, model, pretext head and optimiser;
`_resume` continues from the checkpoint when it belongs to this run; each iteration is one
`_train_step` (Adam with the step schedule of docs/method.md, "Training") followed by three
independent cadence blocks — train metrics every `log_every` steps, validation every `val_every`,
a checkpoint every `checkpoint_every`, each also at the last step (0 = only there); `_finish`
exports the inference model.

- Distributed: launched by `torchrun`, it reads RANK / WORLD_SIZE / LOCAL_RANK from the
  environment (gloo on CPU, NCCL on CUDA). Gradients are averaged over processes after each
  backward, so every process holds the same weights; the global batch is batch_size × world.
- Resume: `<out>/checkpoints/last.pt` holds model (with pretext head), optimiser, step, epoch
  position and RNG states — tensors, numbers, strings, lists and dicts only, loaded with
  `weights_only=True`, so a planted file cannot run code. A run whose fingerprint (configuration +
  content of the train shards and labels) matches continues from there; any other, or an
  unreadable file (one warning line), starts over.
- Debris: temp files of saves killed mid-write (`.last.pt.*.tmp`, `.model.pt.*.tmp`) are removed
  at start.
- A NaN/inf loss on any process stops every process with `TrainingDiverged` naming the step, before
  the optimiser applies it (the last checkpoint stays the last finite state).
- Logging: DVCLive on rank 0, into `results/train` (never touching dvc.yaml), and a tqdm bar.
  Training-time validation is noise-free (the `evaluate` section's noise is for the evaluate
  stage).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import pickle
import random
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ssl_lanes.errors import ConfigError, DataError, SSLLanesError
from ssl_lanes.files import atomic_write, output_lock, remove_debris
from ssl_lanes.params import Params

from ..pipeline.maneuvers.labels import read_labels
from ..pipeline.shards import shard_paths
from ..pipeline.types import Maneuver
from .batch import SceneBatch
from .data import ShardDataset, make_loader
from .losses import prediction_loss
from .metrics import forecast_metrics
from .model import SSLLanesNet
from .predict import export_model, read_model_file
from .pretext import PretextTask, UncertaintyWeighting, attach_pretext, build_pretext

#: TrainParams fields that change only how fast training runs, not what it computes.
_RUNTIME_FIELDS = {"num_workers", "log_every", "val_every", "threads", "checkpoint_every",
                   "device", "out"}
CHECKPOINT_FORMAT = "ssl-lanes-checkpoint"
CHECKPOINT_VERSION = 2


class TrainingDiverged(SSLLanesError):
    """The training loss became NaN or infinite."""


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: torch.device) -> Dist:
    """Join the process group `torchrun` describes in the environment (no-op when absent)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def lr_at(step: int, total: int, params: Params) -> float:
    """lr, then lr_after from `lr_decay_at` of the way through training (docs/method.md)."""
    t = params.train
    return t.lr if step < math.floor(t.lr_decay_at * total) else t.lr_after


def _file_digest(path: Path) -> bytes:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.digest()


def fingerprint(params: Params, shards: Path, labels: Path | None,
                init_map_from: Path | None = None) -> str:
    """Hash of everything that determines the trained weights: the configuration (less the
    runtime fields) and the bytes of the train shards under `shards/train` and, when given, the
    train labels `labels/train.parquet`.

    Full content, not names and sizes: a re-generated split with the same file sizes must not
    resume a run trained on the old one. SHA-256 reads ~1.3 GB/s on one core, a few seconds for
    the ~6 GB Argoverse train split — small next to any training run.
    """
    train = {k: v for k, v in dataclasses.asdict(params.train).items() if k not in _RUNTIME_FIELDS}
    config = {"pretext": list(params.pretext_tasks), "model": dataclasses.asdict(params.model),
              "loss": dataclasses.asdict(params.loss), "train": train,
              "task": {n: dataclasses.asdict(getattr(params, n)) for n in params.pretext_tasks}}
    files = [*shard_paths(Path(shards) / "train")]
    if labels is not None and (Path(labels) / "train.parquet").is_file():
        files.append(Path(labels) / "train.parquet")
    if init_map_from is not None and Path(init_map_from).is_file():
        files.append(Path(init_map_from))
    h = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
    for p in files:
        h.update(f"{p.parent.name}/{p.name}:{p.stat().st_size}:".encode())
        h.update(_file_digest(p))
    return h.hexdigest()[:16]


def _labels_used(params: Params, labels_dir: str | Path | None) -> Path | None:
    """The maneuver label folder when this configuration reads it, else None."""
    needs = "maneuver" in params.pretext_tasks or params.train.maneuver_balance != "none"
    return Path(labels_dir) if labels_dir is not None and needs else None


def run_fingerprint(params: Params, shards_dir: str | Path, labels_dir: str | Path | None,
                    init_map_from: str | Path | None = None) -> str:
    """The fingerprint `run_training` gives a run with these arguments (what its checkpoint
    must carry to be resumed)."""
    return fingerprint(params, Path(shards_dir), _labels_used(params, labels_dir),
                       Path(init_map_from) if init_map_from is not None
                       and params.train.init_map == "pretrain" else None)


# ---- RNG states as plain data (checkpoints load with weights_only=True) -------------------------


def _rng_state() -> dict:
    """Every RNG state as tensors and plain numbers (no numpy arrays, no tuples of Python ints)."""
    _, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # ("MT19937", ...)
    version, internal, gauss_next = random.getstate()
    return {"torch": torch.get_rng_state(),
            "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "python": {"version": int(version),
                       "internal": torch.tensor(internal, dtype=torch.int64),
                       "gauss_next": gauss_next},
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def _set_rng_state(state: dict) -> None:
    n, p = state["numpy"], state["python"]
    keys = n["keys"].numpy()
    if keys.shape != (624,) or not (0 <= keys).all() or not (keys < 2**32).all():
        raise ValueError(f"numpy RNG keys of shape {tuple(keys.shape)}, expected 624 uint32")
    np.random.set_state(("MT19937", keys.astype(np.uint32), int(n["pos"]), int(n["has_gauss"]),
                         float(n["cached_gaussian"])))
    random.setstate((int(p["version"]), tuple(int(x) for x in p["internal"].tolist()),
                     p["gauss_next"]))
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---- losses and gradients ----------------------------------------------------------------------


def _average_gradients(model: torch.nn.Module, world: int, loss: torch.Tensor) -> float:
    """All-reduce mean of every gradient (one flat buffer), missing grads counted as zero.

    The local loss rides in the same buffer; returns its mean over processes, non-finite on every
    process when it is on any (so all of them stop at the same step).
    """
    params = [p for p in model.parameters() if p.requires_grad]
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                      for p in params] + [loss.detach().float().reshape(1)])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).clone()
        offset += n
    return float(flat[-1])


def _global_prediction_total(losses: dict[str, torch.Tensor], params: Params,
                             world: int) -> torch.Tensor:
    """The prediction loss re-normalised by counts summed over all processes.

    Each term is a local sum over a local count (violating pairs, valid steps, terminal actors).
    Scaling it by local_count · world / global_count makes the gradient average over processes
    equal the gradient of the one-process loss on the global batch.
    """
    counts = torch.stack([losses["num_cls"], losses["num_reg"], losses["num_terminal"]]).float()
    total_counts = counts.clone()
    dist.all_reduce(total_counts)
    scale = counts * world / total_counts.clamp(min=1)
    lc = params.loss
    return (lc.cls_weight * losses["cls"] * scale[0] + lc.reg_weight * losses["reg"] * scale[1]
            + lc.terminal_weight * losses["terminal"] * scale[2])


def train_step_losses(model: SSLLanesNet, task: PretextTask | None, batch: SceneBatch,
                      params: Params, generator: torch.Generator,
                      world: int = 1) -> dict[str, torch.Tensor]:
    """Prediction loss + weighted pretext loss of one batch (docs/method.md, "Total loss").

    With several processes the prediction loss is normalised globally (exactly the one-process
    loss on the global batch); pretext losses keep their per-process normalisation.
    """
    node_mask = task.node_mask(batch, generator) if task is not None else None
    out = model(batch, node_mask)
    if out["reg"].shape[2] != batch.actor_future.shape[1]:
        raise ConfigError(f"model.num_preds is {out['reg'].shape[2]} but the shards hold "
                          f"{batch.actor_future.shape[1]} future steps")
    losses = prediction_loss(out["reg"].float(), out["cls"].float(), batch.actor_future,
                             batch.actor_future_valid, params.loss)  # float32 under autocast
    total = losses["total"] if world == 1 else _global_prediction_total(losses, params, world)
    if task is not None:
        terms, diagnostics = task.loss_terms(batch, out, node_mask)
        losses.update(diagnostics)
        losses["pretext"] = torch.stack(list(terms.values())).sum()
        if len(terms) > 1:
            losses.update({f"pretext_{n}": v.detach() for n, v in terms.items()})
        if UncertaintyWeighting.name in model.pretext_heads:
            total, log_vars = model.pretext_heads[UncertaintyWeighting.name](
                {"prediction": total, **terms})
            losses.update(log_vars)
        else:
            total = total + params.train.pretext_weight * losses["pretext"]
    losses["loss"] = total
    return losses


@torch.no_grad()
def validate(model: SSLLanesNet, loader, device: torch.device) -> dict[str, float]:
    """AGENT metrics (K = 1 and 6) over the validation scenes whose AGENT future is complete."""
    model.eval()
    preds, probs, gts = [], [], []
    for batch in loader:
        batch = batch.to(device)
        out = model(batch)
        agent = batch.agent_index[batch.actor_future_valid[batch.agent_index].all(dim=1)]
        preds.append(out["reg"][agent].float().cpu().numpy())
        probs.append(torch.softmax(out["cls"][agent].float(), dim=1).cpu().numpy())
        gts.append(batch.actor_future[agent].float().cpu().numpy())
    model.train()
    if not preds:
        return {}
    return forecast_metrics(np.concatenate(preds), np.concatenate(probs), np.concatenate(gts))


# ---- one run -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainSummary:
    steps: int
    resumed_from: int
    seconds: float
    scenes_per_s: float
    final_loss: float
    model_path: str


@dataclass
class Position:
    """Where training stands: optimiser steps done, and the next batch of the epoch order."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0


@dataclass
class _Run:
    """Everything one training run holds; built by `_setup`, the model part by `_init_model`."""

    params: Params
    ddp: Dist
    device: torch.device
    shards_dir: Path
    out: Path
    key: str  # fingerprint
    dataset: ShardDataset
    loader: Any
    val_loader: Any  # None off rank 0 or without a val split
    total: int  # steps of the whole schedule
    stop: int  # steps this call runs to (total, or fewer with max_steps)
    class_counts: np.ndarray | None
    autocast: Callable[[], AbstractContextManager]
    model: SSLLanesNet | None = None
    task: PretextTask | None = None
    optimizer: torch.optim.Optimizer | None = None
    generator: torch.Generator | None = None
    init_map_from: Path | None = None  # exported model whose map encoder starts the run

    @property
    def ckpt_path(self) -> Path:
        return self.out / "checkpoints" / "last.pt"


def _setup(params: Params, shards_dir: Path, labels_dir: str | Path | None,
           max_steps: int | None, init_map_from: Path | None = None) -> _Run:
    """Device, process group, debris removal, data, schedule length, model and optimiser."""
    t = params.train
    device = pick_device(t.device, int(os.environ.get("LOCAL_RANK", "0")))
    ddp = setup_distributed(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if t.threads:
        torch.set_num_threads(t.threads)
    out = Path(t.out)
    if ddp.main:
        # Only rank 0 writes these files, one at a time and always before going on, so when a
        # run starts none of its own writes is in flight: a temp left here is debris of a killed
        # save. `remove_debris` still spares temps whose owner pid is alive (a second run wrongly
        # sharing this folder), and nothing else is touched (checkpoints/ persists across runs).
        remove_debris(out / "checkpoints" / "last.pt")
        remove_debris(out / "model.pt")
    labels = _labels_used(params, labels_dir)
    label_table = read_labels(labels, "train") if labels is not None else None
    dataset = ShardDataset.for_training(shards_dir / "train", t, labels=label_table,
                                        rank=ddp.rank, world_size=ddp.world)
    if dataset.layout.future_steps != params.model.num_preds:
        raise ConfigError(f"model.num_preds is {params.model.num_preds} but the shards in "
                          f"{shards_dir / 'train'} hold {dataset.layout.future_steps} future steps "
                          f"({dataset.layout.obs_steps} observed): set model.num_preds to "
                          f"{dataset.layout.future_steps}")
    per_epoch = dataset.num_batches(t.batch_size, t.num_workers)
    if per_epoch == 0:
        raise DataError(shards_dir / "train", "no training scenes (check train.fraction)")
    total = t.steps if t.epochs <= 0 else max(1, math.ceil(t.epochs * per_epoch))
    val_loader = None
    if ddp.main and (shards_dir / "val").exists():
        # every val scene once, shard order, never noise (that is the evaluate stage's option)
        val_set = ShardDataset(shards_dir / "val", shuffle=False, rank=0, world_size=1)
        val_loader = make_loader(val_set, t.batch_size, 0)
    class_counts = None
    if label_table is not None:
        codes = label_table.column("maneuver").to_numpy()
        class_counts = np.bincount(codes[codes >= 0], minlength=len(Maneuver))
    use_amp = t.amp and device.type == "cuda"
    run = _Run(params=params, ddp=ddp, device=device, shards_dir=shards_dir, out=out,
               key=run_fingerprint(params, shards_dir, labels_dir, init_map_from),
               dataset=dataset, init_map_from=init_map_from,
               loader=make_loader(dataset, t.batch_size, t.num_workers), val_loader=val_loader,
               total=total, stop=min(total, max_steps) if max_steps is not None else total,
               class_counts=class_counts,
               autocast=(lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if use_amp
               else nullcontext)
    _init_model(run)
    return run


def _init_model(run: _Run) -> None:
    """Seed every RNG, then build model, pretext head, optimiser and mask generator: the state of
    step 0, the same however often it is called."""
    t = run.params.train
    torch.manual_seed(t.seed)
    np.random.seed(t.seed)
    random.seed(t.seed)
    model = SSLLanesNet(run.params.model).to(run.device)
    if t.init_map == "pretrain":
        init_map_encoder(model, run.init_map_from)
    task = build_pretext(run.params.pretext_tasks, run.params, run.params.model,
                         class_counts=run.class_counts)
    attach_pretext(model, task)
    if task is not None and t.pretext_weighting == "uncertainty":
        attach_pretext(model, UncertaintyWeighting(["prediction", *run.params.pretext_tasks]))
    run.model, run.task = model.to(run.device), task
    run.optimizer = torch.optim.Adam(model.parameters(), lr=t.lr)
    run.generator = torch.Generator(device=run.device).manual_seed(t.seed + 7919 * run.ddp.rank)


class _Unusable(Exception):
    """The checkpoint file cannot be resumed from (the message says why)."""


def _say(run: _Run, message: str) -> None:
    if run.ddp.main:
        print(f"train: {message}", file=sys.stderr, flush=True)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= 160 else text[:157] + "..."


def _load_checkpoint(path: Path) -> dict:
    """`path` as checkpoint data, never running code from it; `_Unusable` when it is not one."""
    if path.stat().st_size == 0:
        raise _Unusable("empty file")
    try:
        with warnings.catch_warnings():  # torch's notes on odd files; the problem is said below
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise _Unusable("holds pickled objects other than tensors and plain data "
                        "(refused, nothing of it was run)") from None
    # torch.load raises whatever its zip/pickle readers raise on a damaged file (RuntimeError,
    # EOFError, UnicodeDecodeError, ...); all of them mean the same thing here.
    except Exception as exc:
        raise _Unusable(f"truncated or corrupt ({type(exc).__name__}: {_one_line(exc)})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise _Unusable(f"not a {CHECKPOINT_FORMAT} file (a {type(ckpt).__name__})")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise _Unusable(f"checkpoint version {ckpt.get('version')!r}, this code reads "
                        f"{CHECKPOINT_VERSION}")
    return ckpt


def _restore(run: _Run, ckpt: dict) -> Position:
    """Load `ckpt`'s state into the run; `_Unusable` (with the run half-loaded) if it does not
    fit."""
    try:
        pos = Position(ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"])
        if not all(type(v) is int and v >= 0 for v in dataclasses.astuple(pos)):
            raise ValueError(f"step/epoch/batch_in_epoch must be integers >= 0, got {pos}")
        run.model.load_state_dict(ckpt["model"])
        run.optimizer.load_state_dict(ckpt["optimizer"])
        run.generator.set_state(ckpt["generator"])
        _set_rng_state(ckpt["rng"])
    except (KeyError, TypeError, ValueError, RuntimeError, IndexError, AttributeError) as exc:
        raise _Unusable(f"does not fit this run ({type(exc).__name__}: {_one_line(exc)})"
                        ) from None
    return pos


def _resume(run: _Run) -> Position:
    """The position `last.pt` holds when it belongs to this run (state loaded), else step 0."""
    path = run.ckpt_path
    if not path.exists():
        return Position()
    try:
        ckpt = _load_checkpoint(path)
        if ckpt.get("fingerprint") != run.key:
            _say(run, f"{path} belongs to another configuration or data; training from step 0")
            return Position()
        return _restore(run, ckpt)
    except _Unusable as exc:
        _say(run, f"warning: {path}: {exc}; starting over from step 0")
        _init_model(run)  # whatever _restore loaded before failing is discarded
        return Position()


def _save_checkpoint(run: _Run, pos: Position) -> None:
    if run.ddp.main:
        state = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                 "fingerprint": run.key, "model": run.model.state_dict(),
                 "optimizer": run.optimizer.state_dict(), "step": pos.step, "epoch": pos.epoch,
                 "batch_in_epoch": pos.batch_in_epoch, "generator": run.generator.get_state(),
                 "rng": _rng_state()}
        atomic_write(run.ckpt_path, lambda f: torch.save(state, f))


def _batches(run: _Run, pos: Position) -> Iterator[SceneBatch]:
    """Batches from `pos` on, epoch after epoch, skipping those a resumed run already took;
    `pos.epoch` / `pos.batch_in_epoch` always point just past the batch last yielded."""
    t = run.params.train
    while True:
        run.dataset.set_epoch(pos.epoch)
        seen = 0
        for i, batch in enumerate(run.loader):
            seen += 1
            if i >= pos.batch_in_epoch:
                pos.batch_in_epoch = i + 1
                yield batch
        if seen == 0:
            raise DataError(run.shards_dir / "train", f"no batch of {t.batch_size} scenes per "
                            "process: lower train.batch_size or add data")
        pos.epoch, pos.batch_in_epoch = pos.epoch + 1, 0


def _train_step(run: _Run, batch: SceneBatch, step: int) -> tuple[dict[str, torch.Tensor], float]:
    """One optimiser step at schedule position `step` (steps done so far): (losses, lr).

    Raises `TrainingDiverged` before the update when the loss is not finite on any process.
    """
    lr = lr_at(step, run.total, run.params)
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    with run.autocast():
        losses = train_step_losses(run.model, run.task, batch, run.params, run.generator,
                                   run.ddp.world)
    run.optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if run.ddp.world > 1:
        loss = _average_gradients(run.model, run.ddp.world, losses["loss"])
    else:
        loss = float(losses["loss"].detach())
    if not math.isfinite(loss):
        parts = ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in losses.items()
                          if torch.is_tensor(v) and v.numel() == 1 and v.is_floating_point())
        what = ("training loss" if run.ddp.world == 1 else
                f"training loss (mean of {run.ddp.world} processes)")
        raise TrainingDiverged(f"{what} is {loss} at step {step + 1} (this process: {parts}): "
                               f"look for non-finite values in {run.shards_dir / 'train'} or "
                               "lower train.lr")
    run.optimizer.step()
    return losses, lr


def _due(step: int, every: int, stop: int) -> bool:
    """Whether a block with cadence `every` (0 = only at the end) runs after step `step`."""
    return step == stop or (every > 0 and step % every == 0)


def _train_metrics(losses: dict[str, torch.Tensor], lr: float, rate: float) -> dict[str, float]:
    metrics = {f"train/{name}": float(value.detach()) for name, value in losses.items()
               if torch.is_tensor(value) and value.numel() == 1 and value.is_floating_point()}
    return {**metrics, "train/lr": lr, "train/scenes_per_s": rate}


def _open_live(run: _Run, results_dir: str | Path, resumed: bool):
    """DVCLive on rank 0 (None elsewhere), appending to its files when the run resumed."""
    if not run.ddp.main:
        return None
    from dvclive import Live

    t = run.params.train
    live = Live(dir=str(results_dir), resume=resumed, save_dvc_exp=False, dvcyaml=None,
                report=None)
    live.log_params({"pretext": run.params.pretext_name, "steps": run.total,
                     "world_size": run.ddp.world, "global_batch": t.batch_size * run.ddp.world})
    return live


def _finish(run: _Run, pos: Position, live, seconds: float) -> Path:
    """Exported inference model, DVCLive summary; waits for every process. (The last step's
    checkpoint was written by the loop's cadence block.)"""
    model_path = run.out / "model.pt"
    if run.ddp.main:
        export_model(run.model, model_path, trained_steps=pos.step)
        live.summary["train/steps"] = pos.step
        live.summary["train/seconds"] = round(seconds, 2)
        live.end()
    if run.ddp.world > 1:
        dist.barrier()
    return model_path


def init_map_encoder(model: SSLLanesNet, path: Path | None) -> None:
    """Copy the map encoder (MapNet) of the exported model at `path` into `model`."""
    if path is None:
        raise ConfigError("train.init_map pretrain needs the pretrain stage's model file")
    payload = read_model_file(path)
    if not payload.get("trained_steps"):
        raise ConfigError(f"{path}: trained for {payload.get('trained_steps')} steps, nothing to "
                          "initialise from: set pretrain.steps (e.g. -S pretrain.steps=1000)")
    prefix = "map_net."
    state = {k[len(prefix):]: v for k, v in payload["state_dict"].items() if k.startswith(prefix)}
    try:
        model.map_net.load_state_dict(state)
    except RuntimeError as exc:
        raise DataError(path, f"its map encoder does not fit this model config ({_one_line(exc)})"
                        ) from None


def run_training(params: Params, shards_dir: str | Path, labels_dir: str | Path | None,
                 results_dir: str | Path = "results/train", max_steps: int | None = None,
                 progress: bool = True, init_map_from: str | Path | None = None) -> TrainSummary:
    """Train (or resume) and export `<train.out>/model.pt`. `max_steps` stops early (tests);
    `init_map_from`: the exported model whose map encoder `train.init_map: pretrain` loads.

    Rank 0 holds the output's lock for the whole run: a second run into the same `train.out`
    exits with one line naming the first instead of sharing its checkpoint."""
    with output_lock(Path(params.train.out) / "checkpoints") if int(
            os.environ.get("RANK", "0")) == 0 else nullcontext():
        return _run_training(params, shards_dir, labels_dir, results_dir, max_steps, progress,
                             init_map_from)


def _run_training(params: Params, shards_dir: str | Path, labels_dir: str | Path | None,
                  results_dir: str | Path, max_steps: int | None, progress: bool,
                  init_map_from: str | Path | None) -> TrainSummary:
    t = params.train
    run = _setup(params, Path(shards_dir), labels_dir, max_steps,
                 Path(init_map_from) if init_map_from is not None else None)
    pos = _resume(run)
    resumed_from = pos.step
    live = _open_live(run, results_dir, resumed=resumed_from > 0)
    bar = tqdm(total=run.stop, initial=pos.step, desc=f"train [{params.pretext_name}]", unit="step",
               disable=not (progress and run.ddp.main))
    batches = _batches(run, pos)
    start, scenes, last_loss = time.perf_counter(), 0, float("nan")
    run.model.train()
    try:
        while pos.step < run.stop:
            batch = next(batches).to(run.device)
            losses, lr = _train_step(run, batch, pos.step)
            pos.step += 1
            scenes += batch.num_scenes * run.ddp.world
            last_loss = float(losses["loss"].detach())
            rate = scenes / (time.perf_counter() - start)
            bar.set_postfix(loss=f"{last_loss:.3f}", scenes_s=f"{rate:.1f}")
            bar.update()

            logged: dict[str, float] = {}
            if live is not None and _due(pos.step, t.log_every, run.stop):
                logged.update(_train_metrics(losses, lr, rate))
            if run.val_loader is not None and _due(pos.step, t.val_every, run.stop):
                logged.update({f"val/{k}": v for k, v in
                               validate(run.model, run.val_loader, run.device).items()})
            if logged:
                live.step = pos.step
                for name, value in logged.items():
                    live.log_metric(name, value)
                live.next_step()
            if _due(pos.step, t.checkpoint_every, run.stop):
                _save_checkpoint(run, pos)
    finally:
        batches.close()
        bar.close()
    seconds = time.perf_counter() - start
    model_path = _finish(run, pos, live, seconds)
    return TrainSummary(steps=pos.step, resumed_from=resumed_from, seconds=round(seconds, 2),
                        scenes_per_s=round(scenes / max(seconds, 1e-9), 2),
                        final_loss=last_loss, model_path=str(model_path))
