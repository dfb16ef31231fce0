"""The `train` stage: SSL-Lanes baseline + one pretext task, from the shards.

Short enough to hold in your head (nanoGPT-style): build data, model and pretext head; loop
over batches with Adam and SPEC §6's step schedule; checkpoint; export the inference model.

- Distributed: launched by `torchrun`, it reads RANK / WORLD_SIZE / LOCAL_RANK from the
  environment (gloo on CPU, NCCL on CUDA). Gradients are averaged over processes after each
  backward, so every process holds the same weights; the global batch is batch_size × world.
- Resume: `<out>/checkpoints/last.pt` holds model (with pretext head), optimiser, step, epoch
  position and RNG states. A run whose configuration and data fingerprint match it continues
  from there; anything else starts over.
- Logging: DVCLive on rank 0, into `results/train` (never touching dvc.yaml), and a tqdm bar.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_write
from ssl_lanes.params import Params

from ..pipeline.maneuvers import read_labels
from ..pipeline.types import Maneuver
from .batch import SceneBatch
from .data import ShardDataset, make_loader
from .losses import prediction_loss
from .metrics import forecast_metrics
from .model import SSLLanesNet
from .predict import export_model
from .pretext import attach_pretext, build_pretext

#: TrainParams fields that change only how fast training runs, not what it computes.
_RUNTIME_FIELDS = {"num_workers", "log_every", "val_every", "threads", "checkpoint_every",
                   "device", "out"}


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
    """SPEC §6: lr, then lr_after from `lr_decay_at` of the way through training."""
    t = params.train
    return t.lr if step < math.floor(t.lr_decay_at * total) else t.lr_after


def fingerprint(params: Params, shards: Path, labels: Path | None) -> str:
    """Hash of everything that determines the trained weights: config and input files."""
    train = {k: v for k, v in dataclasses.asdict(params.train).items() if k not in _RUNTIME_FIELDS}
    config = {"pretext": params.pretext, "model": dataclasses.asdict(params.model),
              "loss": dataclasses.asdict(params.loss), "train": train,
              "task": dataclasses.asdict(getattr(params, params.pretext))
              if params.pretext != "none" else None}
    files = sorted(p for d in (shards, labels) if d is not None and d.exists()
                   for p in d.rglob("*") if p.is_file())
    h = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
    for p in files:
        h.update(f"{p.relative_to(p.parents[1])}:{p.stat().st_size}".encode())
    return h.hexdigest()[:16]


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _average_gradients(model: torch.nn.Module, world: int) -> None:
    """All-reduce mean of every gradient (one flat buffer), missing grads counted as zero."""
    params = [p for p in model.parameters() if p.requires_grad]
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1)
                      for p in params])
    dist.all_reduce(flat)
    flat /= world
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).clone()
        offset += n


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


def train_step_losses(model: SSLLanesNet, task, batch: SceneBatch, params: Params,
                      generator: torch.Generator, world: int = 1) -> dict[str, torch.Tensor]:
    """Prediction loss + weighted pretext loss of one batch (SPEC §5).

    With several processes the prediction loss is normalised globally (exactly the one-process
    loss on the global batch); pretext losses keep their per-process normalisation.
    """
    node_mask = task.node_mask(batch, generator) if task is not None else None
    out = model(batch, node_mask)
    losses = prediction_loss(out["reg"].float(), out["cls"].float(), batch.actor_future,
                             batch.actor_future_valid, params.loss)  # float32 under autocast
    total = losses["total"] if world == 1 else _global_prediction_total(losses, params, world)
    if task is not None:
        pre = task.loss(batch, out, model, node_mask)
        losses.update(pre)
        total = total + params.train.pretext_weight * pre["pretext"]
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


@dataclass(frozen=True)
class TrainSummary:
    steps: int
    resumed_from: int
    seconds: float
    scenes_per_s: float
    final_loss: float
    model_path: str


def run_training(params: Params, shards_dir: str | Path, labels_dir: str | Path | None,
                 results_dir: str | Path = "results/train", max_steps: int | None = None,
                 progress: bool = True) -> TrainSummary:
    """Train (or resume) and export `<train.out>/model.pt`. `max_steps` stops early (tests)."""
    t = params.train
    device = pick_device(t.device, int(os.environ.get("LOCAL_RANK", "0")))
    ddp = setup_distributed(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if t.threads:
        torch.set_num_threads(t.threads)
    shards_dir = Path(shards_dir)
    labels = Path(labels_dir) if labels_dir is not None and params.pretext == "maneuver" else None
    out = Path(t.out)
    ckpt_path = out / "checkpoints" / "last.pt"

    torch.manual_seed(t.seed)
    np.random.seed(t.seed)
    random.seed(t.seed)
    label_table = read_labels(labels, "train") if labels is not None else None
    dataset = ShardDataset.for_training(shards_dir / "train", t, labels=label_table,
                                        rank=ddp.rank, world_size=ddp.world)
    loader = make_loader(dataset, t.batch_size, t.num_workers)
    per_epoch = dataset.num_batches(t.batch_size, t.num_workers)
    if per_epoch == 0:
        raise DataError(shards_dir / "train", "no training scenes (check train.fraction)")
    total = t.steps if t.epochs <= 0 else max(1, math.ceil(t.epochs * per_epoch))

    model = SSLLanesNet(params.model).to(device)
    class_counts = None
    if label_table is not None:
        codes = label_table.column("maneuver").to_numpy()
        class_counts = np.bincount(codes[codes >= 0], minlength=len(Maneuver))
    task = build_pretext(params.pretext, params, params.model, class_counts=class_counts)
    attach_pretext(model, task)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=t.lr)
    generator = torch.Generator(device=device).manual_seed(t.seed + 7919 * ddp.rank)

    step, epoch, batch_in_epoch, resumed_from = 0, 0, 0, 0
    key = fingerprint(params, shards_dir, labels)
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ckpt.get("fingerprint") == key:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            step, epoch, batch_in_epoch = ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]
            generator.set_state(ckpt["generator"])
            _set_rng_state(ckpt["rng"])
            resumed_from = step

    live = None
    if ddp.main:
        from dvclive import Live

        live = Live(dir=str(results_dir), resume=resumed_from > 0, save_dvc_exp=False,
                    dvcyaml=None, report=None)
        live.log_params({"pretext": params.pretext, "steps": total, "world_size": ddp.world,
                         "global_batch": t.batch_size * ddp.world})
    stop = min(total, max_steps) if max_steps is not None else total
    bar = tqdm(total=stop, initial=step, desc=f"train [{params.pretext}]", unit="step",
               disable=not (progress and ddp.main))
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if t.amp and
                device.type == "cuda" else nullcontext())

    def save_checkpoint() -> None:
        if ddp.main:
            state = {"fingerprint": key, "model": model.state_dict(),
                     "optimizer": optimizer.state_dict(), "step": step, "epoch": epoch,
                     "batch_in_epoch": batch_in_epoch, "generator": generator.get_state(),
                     "rng": _rng_state()}
            atomic_write(ckpt_path, lambda f: torch.save(state, f))

    val_loader = None
    if ddp.main and (shards_dir / "val").exists():
        val_set = ShardDataset.for_evaluation(shards_dir / "val", params.evaluate,
                                              rank=0, world_size=1)
        val_loader = make_loader(val_set, t.batch_size, 0)

    start, scenes, last_loss = time.perf_counter(), 0, float("nan")
    model.train()
    while step < stop:
        dataset.set_epoch(epoch)
        seen = 0
        for i, batch in enumerate(loader):
            seen += 1
            if i < batch_in_epoch:  # resuming inside an epoch: skip what was already seen
                continue
            batch = batch.to(device)
            lr = lr_at(step, total, params)
            for group in optimizer.param_groups:
                group["lr"] = lr
            with autocast:
                losses = train_step_losses(model, task, batch, params, generator, ddp.world)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            if ddp.world > 1:
                _average_gradients(model, ddp.world)
            optimizer.step()
            step, batch_in_epoch = step + 1, i + 1
            scenes += batch.num_scenes * ddp.world
            last_loss = float(losses["loss"].detach())
            rate = scenes / (time.perf_counter() - start)
            bar.set_postfix(loss=f"{last_loss:.3f}", scenes_s=f"{rate:.1f}")
            bar.update()
            if live is not None and (step % t.log_every == 0 or step == stop):
                live.step = step
                for name, value in losses.items():
                    if torch.is_tensor(value) and value.numel() == 1 and value.is_floating_point():
                        live.log_metric(f"train/{name}", float(value.detach()))
                live.log_metric("train/lr", lr)
                live.log_metric("train/scenes_per_s", rate)
                if val_loader is not None and (step == stop or (t.val_every and
                                                                step % t.val_every == 0)):
                    for name, value in validate(model, val_loader, device).items():
                        live.log_metric(f"val/{name}", value)
                live.next_step()
            if step % t.checkpoint_every == 0 or step == stop:
                save_checkpoint()
            if step >= stop:
                break
        else:
            if seen == 0:
                raise DataError(shards_dir / "train", f"no batch of {t.batch_size} scenes per "
                                "process: lower train.batch_size or add data")
            epoch, batch_in_epoch = epoch + 1, 0
    bar.close()
    save_checkpoint()
    seconds = time.perf_counter() - start
    model_path = out / "model.pt"
    if ddp.main:
        export_model(model, model_path)
        if live is not None:
            live.summary["train/steps"] = step
            live.summary["train/seconds"] = round(seconds, 2)
            live.end()
    if ddp.world > 1:
        dist.barrier()
    return TrainSummary(steps=step, resumed_from=resumed_from, seconds=round(seconds, 2),
                        scenes_per_s=round(scenes / max(seconds, 1e-9), 2),
                        final_loss=last_loss, model_path=str(model_path))
