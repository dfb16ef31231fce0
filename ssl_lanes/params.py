"""Typed view of `params.yaml`: one frozen dataclass per stage section.

Every default lives in `params.yaml`; the dataclass defaults below only mirror it so that library
code and tests can build configs without a file. Unknown keys are errors, not silently ignored.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from .errors import ConfigError
from .user_files import read_yaml

T = TypeVar("T")

# ---- choice types: every field with a fixed set of values is one of these Literals, checked once
# here, when params.yaml is read (`load_params`); the code that consumes a field does not re-check.

#: A pretext task's decoder: `linear` (the paper's linear transformation Θ_ss; the reference's one
#: `nn.Linear`) or `mlp` (LinearRes + linear, the shape of LaneGCN's prediction heads).
HeadKind = Literal["linear", "mlp"]
#: The named synthetic datasets (`pipeline/synth/profiles.py`).
SynthProfileName = Literal["tiny", "default", "dense"]
#: On-disk layout `ssl-lanes synth` writes (docs/format.md): Argoverse v1 CSVs + city maps, or
#: Argoverse 2 scenario Parquet + log map JSON folders (110-step scenes).
SynthFormat = Literal["argoverse1", "argoverse2"]
#: A bad raw sequence fails the split, or is skipped and listed in the split's report.
OnError = Literal["fail", "skip"]
#: Scene rotation during training: none, uniform random, or the paper's 12 × 30°.
Rotation = Literal["none", "random", "discrete12"]
Device = Literal["auto", "cpu", "cuda"]
#: City codes as shards store them: Argoverse v1's two, then Argoverse 2's six (its `city` column).
CityName = Literal["MIA", "PIT", "austin", "dearborn", "miami", "palo-alto", "pittsburgh",
                   "washington-dc"]
#: Lane masking: ⌊ratio · n⌋ nodes of every lane, or of every scene whatever their lane.
MaskMode = Literal["lane", "random"]
#: Units of the reconstructed centres: scene-frame metres / 100, or metres (the literal rule).
CentreUnits = Literal["range", "metres"]
D2ILoss = Literal["regression", "classification"]
SuccessPositives = Literal["anywhere", "radius"]
NoiseTarget = Literal["agents", "lanes"]
ManeuverBalance = Literal["none", "straight2x"]


@dataclass(frozen=True)
class Range:
    """Bounds of a numeric field (`Annotated[int, Range(...)]`), checked when params.yaml is read;
    every float field must also be finite."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # lo itself excluded

    def check(self, value: float, where: str) -> None:
        low_ok = self.lo is None or (value > self.lo if self.lo_open else value >= self.lo)
        if not low_ok or (self.hi is not None and value > self.hi):
            raise ConfigError(f"{where}: expected {self}, got {value!r}")

    def __str__(self) -> str:
        def num(x: float | None) -> str:
            return str(int(x)) if x is not None and float(x).is_integer() else f"{x:g}"

        if self.hi is not None:
            return f"a value in {'(' if self.lo_open else '['}{num(self.lo)}, {num(self.hi)}]"
        return f"a value {'>' if self.lo_open else '>='} {num(self.lo)}"


# ---- range types: every numeric field is one of these (or checked in its section's
# __post_init__); `load_params` rejects NaN, ±inf and values outside the range, naming the key.

#: A count or size of at least one (batch sizes, shard sizes, model widths).
PosInt = Annotated[int, Range(1)]
#: A count where 0 means "none" or "the default" (workers, hops, steps, cadences).
NonNegInt = Annotated[int, Range(0)]
#: A random seed: numpy's legacy seeding takes [0, 2**32).
Seed = Annotated[int, Range(0, 2**32 - 1)]
#: A learning rate: > 0.
PosFloat = Annotated[float, Range(0, lo_open=True)]
#: A weight, distance, margin or exponent: >= 0.
NonNegFloat = Annotated[float, Range(0)]
#: A fraction of training, [0, 1].
UnitFloat = Annotated[float, Range(0, 1)]
#: An angle in degrees, [0, 180].
AngleDeg = Annotated[float, Range(0, 180)]

#: The pretext tasks of the paper, in registry order (`train/pretext/__init__.py: TASKS`).
PretextTaskName = Literal["mask", "d2i", "maneuver", "success"]
#: `pretext`: one task or `none` (the baseline); a list of tasks is `tuple[PretextTaskName, ...]`.
PretextName = Literal["none", PretextTaskName]


@dataclass(frozen=True)
class DataParams:
    """Where the dataset root is (the synthetic default or a real download), and its format."""

    root: str = "data/synthetic"
    #: auto: Argoverse v1 or Argoverse 2 by the root's layout (docs/format.md).
    format: Literal["auto", "argoverse1", "argoverse2"] = "auto"


@dataclass(frozen=True)
class SynthParams:
    """`ssl-lanes synth`: the embedded synthetic two-city dataset."""

    profile: SynthProfileName = "default"
    seed: Seed = 0
    out: str = "data/synthetic"
    #: argoverse2: the same cities in the Argoverse 2 layout; `data.format: auto` then reads the
    #: root as Argoverse 2 (needs `model.num_preds: 60`; README "Using Argoverse 2").
    format: SynthFormat = "argoverse1"
    #: Per-split sequence counts; None keeps the profile's preset.
    train: NonNegInt | None = None
    val: NonNegInt | None = None
    test: NonNegInt | None = None


@dataclass(frozen=True)
class PreprocessParams:
    """`ssl-lanes preprocess`: raw sequences → Parquet shards (docs/format.md)."""

    out: str = "data/shards"
    shard_size: PosInt = 2048  # scenes per shard file (≈ 100 shards for the full train split)
    row_group_size: PosInt = 128  # scenes per Parquet row group
    workers: NonNegInt = 0  # 0 = all cores
    on_error: OnError = "fail"  # skipped sequences are listed in the split's report
    pred_range: tuple[float, float, float, float] = (-100.0, 100.0, -100.0, 100.0)
    cross_dist: NonNegFloat = 6.0
    cross_angle_deg: AngleDeg = 45.0

    def __post_init__(self) -> None:
        if self.shard_size < 1 or self.row_group_size < 1:
            raise ConfigError("preprocess.shard_size and row_group_size must be >= 1")
        x0, x1, y0, y1 = self.pred_range
        if not (x0 < x1 and y0 < y1):
            raise ConfigError("preprocess.pred_range must be [x_min, x_max, y_min, y_max] with "
                              f"x_min < x_max and y_min < y_max, got {list(self.pred_range)}")


@dataclass(frozen=True)
class ManeuverLabelsParams:
    """`maneuver_labels`: the `maneuvers` stage, `ssl-lanes maneuvers` (docs/labels.md#maneuvers).

    Not the `maneuver` section, which configures the pretext task that trains on these labels.
    """

    out: str = "data/maneuvers"
    lateral_angle_deg: float = 20.0  # |atan2(y, x)| of the endpoint above this → lateral group
    #: Endpoints closer than this (m) to the origin count as longitudinal whatever their angle
    #: (a parked AGENT's endpoint is measurement noise); 0 = the plain angle rule.
    stationary_radius: float = 0.0
    sample_size: int = 20000  # largest fit sample per group (seeded random subset beyond)
    seed: Seed = 0  # sample draw and k-means initialisation
    size_tolerance: float = 0.01  # size_min/max = floor/ceil((1 ∓ tol) n / k)
    lateral_equal_size: bool = True  # size limits on the 2 lateral clusters too (paper)
    n_init: int = 10
    max_iter: int = 300
    lane_width: float = 3.8  # m: start/end must lie this close to their lane's centerline
    heading_tolerance_deg: float = 45.0  # lane segment vs motion heading, for the nearest lane
    #: Lanes within this (m) of the nearest aligned lane also count as nearest (forks, merges).
    tie_margin: float = 0.5
    #: End heading over the last ≥ this many metres of the future (0 = future[28] → future[29]).
    heading_baseline: float = 1.0
    successor_hops: int = 3  # successor-chain depth of the start lane searched for neighbours
    figure: bool = True  # write endpoints.png
    figure_points: int = 20000  # most train endpoints drawn (seeded subsample)

    def __post_init__(self) -> None:
        if not 0.0 < self.lateral_angle_deg < 180.0:
            raise ConfigError("maneuver_labels.lateral_angle_deg must be in (0, 180)")
        if self.sample_size < 3:
            raise ConfigError("maneuver_labels.sample_size must be >= 3")
        if not 0.0 <= self.size_tolerance < 1.0:
            raise ConfigError("maneuver_labels.size_tolerance must be in [0, 1)")
        if self.n_init < 1 or self.max_iter < 1 or self.successor_hops < 0:
            raise ConfigError("maneuver_labels.n_init, max_iter must be >= 1, successor_hops >= 0")
        if self.lane_width <= 0 or not 0 < self.heading_tolerance_deg <= 180:
            raise ConfigError("maneuver_labels.lane_width must be > 0, "
                              "heading_tolerance_deg in (0, 180]")
        if self.tie_margin < 0 or self.heading_baseline < 0:
            raise ConfigError("maneuver_labels.tie_margin and heading_baseline must be >= 0")
        if self.stationary_radius < 0 or self.figure_points < 1:
            raise ConfigError("maneuver_labels.stationary_radius must be >= 0, figure_points >= 1")


@dataclass(frozen=True)
class ModelParams:
    """`model`: SSL-Lanes architecture (docs/method.md#model) [ref values as defaults]."""

    n_actor: PosInt = 128
    n_map: PosInt = 128
    num_fuse: NonNegInt = 2
    num_mods: PosInt = 6
    num_preds: PosInt = 30
    m2a_dist: NonNegFloat = 12.0
    a2a_dist: NonNegFloat = 100.0


@dataclass(frozen=True)
class LossParams:
    """`loss`: prediction-loss constants and weights (docs/method.md#losses), ref defaults."""

    cls_th: NonNegFloat = 2.0  # max-margin only for actors whose best mode ends within this (m)
    #: Modes within this (m) of the best endpoint error are not pushed down.
    cls_ignore: NonNegFloat = 0.2
    mgn: NonNegFloat = 0.2  # score margin
    #: Terminal term for actors whose last valid future index is at least this.
    terminal_min_last: NonNegInt = 16
    cls_weight: NonNegFloat = 1.0
    reg_weight: NonNegFloat = 1.0
    terminal_weight: NonNegFloat = 1.0
    #: Actors whose last valid future step index is below this are left out of the prediction
    #: loss (1, the reference: an actor seen at future step 0 only has nothing to regress).
    min_last_step: NonNegInt = 1


@dataclass(frozen=True)
class MaskParams:
    """`mask`: lane-masking pretext (docs/method.md#lane-masking)."""

    ratio: float = 0.4  # m_a: fraction of each lane's nodes masked (random mode: of all nodes)
    mode: MaskMode = "lane"
    seg_weight: NonNegFloat = 0.7
    ctr_weight: NonNegFloat = 0.3
    #: Units of the reconstructed centres: `range` (scene-frame metres / 100, the ±100 m crop ≈ ±1,
    #: like the segment vectors) or `metres` (the literal rule: an MSE of ~10³ m² that dominates
    #: the total loss).
    ctr_units: CentreUnits = "range"
    head: HeadKind = "linear"

    def __post_init__(self) -> None:
        if not 0.0 < self.ratio < 1.0:
            raise ConfigError("mask.ratio must be in (0, 1)")


@dataclass(frozen=True)
class D2IParams:
    """`d2i`: distance-to-intersection pretext (docs/labels.md#distance-to-intersection)."""

    #: regression (on 1/d) | classification (bins 1, 2, …, max_hops − 1, ≥ max_hops)
    loss: D2ILoss = "regression"
    max_hops: int = 5
    head: HeadKind = "linear"

    def __post_init__(self) -> None:
        if self.max_hops < 1:
            raise ConfigError("d2i.max_hops must be >= 1")


@dataclass(frozen=True)
class ManeuverTaskParams:
    """`maneuver`: maneuver-classification pretext (labels from the maneuvers stage, whose
    section is `maneuver_labels`)."""

    class_weights: Literal["none", "inverse_frequency"] = "none"
    head: HeadKind = "linear"


@dataclass(frozen=True)
class SuccessParams:
    """`success`: success/failure end-point pretext (docs/labels.md#success-and-failure)."""

    radius: NonNegFloat = 30.0  # candidate nodes within this of the AGENT at step 19 (m)
    epsilon: NonNegFloat = 2.0  # positive when within this of the AGENT's last valid position (m)
    att_dist: NonNegFloat = 8.0  # actors → nodes attention range (m)
    alpha: NonNegFloat = 2.0  # focal loss exponents
    beta: NonNegFloat = 4.0
    #: `anywhere`: every node within epsilon of the AGENT's end is a positive, however far from
    #: the AGENT (the reference); `radius`: only candidates within `radius` can be positives.
    positives: SuccessPositives = "anywhere"
    head: HeadKind = "linear"


@dataclass(frozen=True)
class TrainParams:
    """`train`: optimisation, data loading and checkpointing (docs/method.md#training)."""

    out: str = "data/train"  # checkpoints and exported model
    batch_size: PosInt = 32  # per process
    epochs: NonNegFloat = 0.0  # training length in epochs of the (fractional) train split ...
    steps: NonNegInt = 1000  # ... or in optimiser steps when epochs is 0
    lr: PosFloat = 1e-3
    lr_decay_at: UnitFloat = 0.775  # fraction of training after which lr drops (62 of 80 epochs)
    lr_after: NonNegFloat = 1e-4
    pretext_weight: NonNegFloat = 1.0  # α₂; the prediction loss has α₁ = 1
    #: fixed: prediction + pretext_weight · Σ pretext losses; uncertainty: learned
    #: homoscedastic-uncertainty weights (Kendall, Gal & Cipolla 2018), one log-variance s per
    #: loss (prediction included): Σ exp(−s)·L + s.
    pretext_weighting: Literal["fixed", "uncertainty"] = "fixed"
    seed: Seed = 0
    device: Device = "auto"
    amp: bool = False  # bfloat16/float16 autocast on CUDA
    num_workers: NonNegInt = 1  # DataLoader worker processes per training process
    rotation: Rotation = "none"
    #: Train on exactly this fraction of the train split: one fixed subset chosen by seq id,
    #: the same for every seed (the paper's "25 % of train" is 0.25).
    fraction: float = 1.0
    #: New-domain training: every scene of this city plus `other_city_fraction` of the others
    #: (the paper: 100 % PIT + 20 % MIA); None = every city in full.
    city: CityName | None = None
    other_city_fraction: float = 0.2
    #: straight2x: maintain-speed scenes twice as frequent as each other maneuver class (the
    #: paper's imbalanced training; needs the maneuver labels).
    maneuver_balance: ManeuverBalance = "none"
    checkpoint_every: NonNegInt = 100  # steps
    log_every: NonNegInt = 20  # steps
    val_every: NonNegInt = 0  # steps between validation passes; 0 = only at the end
    threads: NonNegInt = 0  # torch intra-op threads per process; 0 = torch default
    #: pretrain: initialise the map encoder from the `pretrain` stage's lane-masking model (the
    #: paper's final recipe, with `rotation: discrete12`); none: random initialisation.
    init_map: Literal["none", "pretrain"] = "none"

    def __post_init__(self) -> None:
        if not 0.0 < self.fraction <= 1.0 or self.batch_size < 1:
            raise ConfigError("train.fraction must be in (0, 1] and batch_size >= 1")
        if not 0.0 <= self.other_city_fraction <= 1.0:
            raise ConfigError("train.other_city_fraction must be in [0, 1]")
        if self.epochs <= 0 and self.steps < 1:
            raise ConfigError("train: set epochs > 0 or steps >= 1")


@dataclass(frozen=True)
class PretrainParams:
    """`pretrain`: the lane-masking model whose map encoder initialises `train` when
    `train.init_map` is `pretrain` (the paper's final recipe). Its own schedule and mask settings:
    changing a `train`, `mask` or pretext parameter never retrains it; its own section, `model`
    and `loss` do."""

    out: str = "data/pretrain"
    #: Optimiser steps; 0 = no pretraining: the stage writes an untrained placeholder in seconds
    #: (and `train.init_map: pretrain` refuses it).
    steps: NonNegInt = 0
    batch_size: PosInt = 32
    lr: PosFloat = 1e-3
    lr_decay_at: UnitFloat = 0.775
    lr_after: NonNegFloat = 1e-4
    pretext_weight: NonNegFloat = 1.0
    #: None: `train.seed`, one encoder per training seed (scenes: always the training run's
    #: selection, `train.fraction` / `city` / `other_city_fraction` / `maneuver_balance`)
    seed: Seed | None = None
    rotation: Rotation = "none"
    mask: MaskParams = field(default_factory=MaskParams)

    def __post_init__(self) -> None:
        if self.steps < 0 or self.batch_size < 1:
            raise ConfigError("pretrain.steps must be >= 0 and pretrain.batch_size >= 1")


@dataclass(frozen=True)
class EvaluateParams:
    """`evaluate`: Argoverse metrics on val (docs/method.md#metrics), forecasts, figure."""

    out: str = "results/evaluate"
    batch_size: PosInt = 32
    noise_sigma: float = 0.0  # docs/method.md#validation-noise; 0 = off
    noise_target: NoiseTarget = "agents"
    noise_prob: float = 0.25  # probability an agent track / lane node is perturbed
    figure_scenes: int = 4
    seed: Seed = 0
    city: CityName | None = None  # score this city's validation scenes only
    #: difficult: only turning and lane-changing scenes (by maneuver pseudo-label);
    #: difficult_truth: the same by the synthetic generator's ground truth.
    subset: Literal["all", "difficult", "difficult_truth"] = "all"

    def __post_init__(self) -> None:
        if self.noise_sigma < 0 or not 0.0 <= self.noise_prob <= 1.0:
            raise ConfigError("evaluate.noise_sigma must be >= 0 and noise_prob in [0, 1]")
        if self.figure_scenes < 1:  # scenes.png is a declared output of the stage
            raise ConfigError("evaluate.figure_scenes must be >= 1")


#: The pretext tasks (`PretextTaskName`); `pretext: none` trains the baseline.
PRETEXT_TASKS: tuple[str, ...] = typing.get_args(PretextTaskName)


@dataclass(frozen=True)
class Params:
    data: DataParams = field(default_factory=DataParams)
    synth: SynthParams = field(default_factory=SynthParams)
    preprocess: PreprocessParams = field(default_factory=PreprocessParams)
    maneuver_labels: ManeuverLabelsParams = field(default_factory=ManeuverLabelsParams)
    #: none | mask | d2i | maneuver | success, or a list of tasks trained together, e.g.
    #: `dvc exp run -S 'pretext=[mask,success]'` (weighted by `train.pretext_weighting`).
    pretext: PretextName | tuple[PretextTaskName, ...] = "none"
    model: ModelParams = field(default_factory=ModelParams)
    loss: LossParams = field(default_factory=LossParams)
    mask: MaskParams = field(default_factory=MaskParams)
    d2i: D2IParams = field(default_factory=D2IParams)
    maneuver: ManeuverTaskParams = field(default_factory=ManeuverTaskParams)
    success: SuccessParams = field(default_factory=SuccessParams)
    pretrain: PretrainParams = field(default_factory=PretrainParams)
    train: TrainParams = field(default_factory=TrainParams)
    evaluate: EvaluateParams = field(default_factory=EvaluateParams)

    def __post_init__(self) -> None:
        if not isinstance(self.pretext, str) and (
                not self.pretext or len(set(self.pretext)) < len(self.pretext)):
            raise ConfigError(f"pretext: a list must name one or more distinct tasks among "
                              f"{', '.join(PRETEXT_TASKS)}, got {list(self.pretext)}")

    @property
    def pretext_tasks(self) -> tuple[str, ...]:
        """The pretext tasks trained with the baseline, in the order given (() = baseline)."""
        if isinstance(self.pretext, str):
            return () if self.pretext == "none" else (self.pretext,)
        return tuple(self.pretext)

    @property
    def pretext_name(self) -> str:
        """"none", one task's name, or the tasks joined by "+" (for logs and file names)."""
        return "+".join(self.pretext_tasks) or "none"


def _check_scalar(hint: Any, value: Any, where: str) -> Any:
    """Accept `value` for a scalar field annotated `hint` (int, float, str, bool, or `X | None`,
    a `Range`-annotated number); a float must be finite."""
    if typing.get_origin(hint) is Annotated:
        base, *marks = typing.get_args(hint)
        value = _check_scalar(base, value, where)
        for mark in marks:
            if isinstance(mark, Range):
                mark.check(value, where)
        return value
    if typing.get_origin(hint) is tuple:
        items = typing.get_args(hint)
        if len(items) == 2 and items[1] is Ellipsis:  # tuple[X, ...]: a list of any length
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{where}: expected a list, got {value!r}")
            return tuple(_check_scalar(items[0], v, where) for v in value)
        if not isinstance(value, (list, tuple)) or len(value) != len(items):
            raise ConfigError(f"{where}: expected a list of {len(items)} values, got {value!r}")
        return tuple(_check_scalar(t, v, where) for t, v in zip(items, value, strict=True))
    args = typing.get_args(hint) or (hint,)
    if typing.get_origin(hint) is Literal:
        args = (hint,)
    if value is None and type(None) in args:
        return None
    for t in args:
        if typing.get_origin(t) is Annotated:  # `Range`-annotated number | None
            base = typing.get_args(t)[0]
            if isinstance(value, (int, float)) and not isinstance(value, bool) and (
                    base is float or type(value) is base):
                return _check_scalar(t, value, where)
            continue
        if typing.get_origin(t) is tuple and isinstance(value, (list, tuple)):
            return _check_scalar(t, value, where)
        if typing.get_origin(t) is Literal:
            if value in typing.get_args(t) and type(value) is not bool:
                return value
            continue
        if t is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(f"{where}: expected a finite number, got {value!r}")
            return float(value)
        if t in (int, str, bool) and type(value) is t:
            return value
    raise ConfigError(f"{where}: expected {' | '.join(map(_type_name, args))}, got {value!r}")


def _type_name(t: Any) -> str:
    """`a | b` for a Literal, `a list of (…)` for `tuple[X, ...]`, else the type's name."""
    if typing.get_origin(t) is Annotated:
        return _type_name(typing.get_args(t)[0])
    if typing.get_origin(t) is Literal:
        return " | ".join(map(str, typing.get_args(t)))
    items = typing.get_args(t)
    if typing.get_origin(t) is tuple and len(items) == 2 and items[1] is Ellipsis:
        return f"a list of ({_type_name(items[0])})"
    return getattr(t, "__name__", str(t))


def _build(cls: type[T], raw: Any, where: str) -> T:
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls, include_extras=True)
    unknown = sorted(set(raw) - set(hints))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}")
    values = {}
    for name, value in raw.items():
        hint, key = hints[name], f"{where}: {name}"
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, value, f"{where}: {name}")
        else:
            values[name] = _check_scalar(hint, value, key)
    return cls(**values)


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read `params.yaml`; a missing file gives the built-in defaults."""
    p = Path(path)
    if not p.exists() and not p.is_symlink():
        return Params()
    raw = read_yaml(p) or {}
    try:
        return _build(Params, raw, str(p))
    except ConfigError as exc:  # a section's own check (__post_init__) names no file
        msg = str(exc)
        raise ConfigError(msg if msg.startswith(f"{p}: ") else f"{p}: {msg}") from None
