"""The `maneuvers` stage: scan every split's shards, fit on train, label every split, write the
label folder (docs/labels.md#maneuvers), and the metrics: per-split counts, agreement with the
synthetic root's `ground_truth.csv`, timings.

Outputs (the folder is written as one unit: built under a temporary name, then swapped in;
same shards and params → identical bytes):
    OUT/centres.json        the fitted centres with their names and codes (reloadable model)
    OUT/fit_report.json     group sizes, sample sizes, seed, size limits, cluster sizes
    OUT/<split>.parquet     labels.OUTPUT_SCHEMA; sorted by seq_id
    OUT/endpoints.png       optional figure: train endpoints coloured by label, the centres
The returned metrics are for `results/maneuvers_report.json` and, through `summary`, for
`results/maneuvers.json`; they are the only place timings go.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from ssl_lanes.errors import DataError
from ssl_lanes.files import atomic_folder, atomic_write, atomic_write_json
from ssl_lanes.params import ManeuverLabelsParams

from ..constants import SPLITS
from ..shards import ShardRows, iter_shard, shard_paths
from .fit import CENTRES_FILE, ManeuverModel, fit_endpoints
from .labels import CLASS_NAMES, GROUP_NAMES, LATERAL, LONGITUDINAL, NONE, OUTPUT_SCHEMA
from .lane_change import lane_change_rule

FIT_REPORT_FILE = "fit_report.json"
FIGURE_FILE = "endpoints.png"
GROUND_TRUTH_FILE = "ground_truth.csv"

#: Shard columns this stage reads (the lane graph only for files with labelled scenes).
FUTURE_COLUMNS = ("future", "future_valid")
COLUMNS = ("future", "future_valid", "lane_ids", "node_ctrs", "node_feats", "turn", "lane_idcs",
           "suc_pairs", "left_pairs", "right_pairs")


# ---------------------------------------------------------------------------------------------
# scanning shards


@dataclass(frozen=True)
class SplitScan:
    """Per scene of one split, in shard order: the AGENT endpoint (NaN without a full future)
    and the lane-change rule's result (False without a full future)."""

    split: str
    seq_id: np.ndarray  # (n,) int64
    endpoint: np.ndarray  # (n, 2) float64
    lane_change: np.ndarray  # (n,) bool

    def __len__(self) -> int:
        return int(self.seq_id.shape[0])


def agent_futures(rows: ShardRows, heading_baseline: float = 0.0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per scene of a row group: the AGENT endpoint future[29] (B, 2), its end heading vector
    (B, 2), float64, NaN where the AGENT future is not fully valid, and that full-future mask.

    End heading = future[29] − q for the latest q of (origin, future[0..28]) at least
    `heading_baseline` metres from future[29] (0 → future[29] − future[28]; at walking speed one
    0.1 s step is mostly noise); the origin → end direction if none is that far, +x if the AGENT
    did not move at all.
    """
    b = len(rows)
    end = np.full((b, 2), np.nan)
    heading = np.full((b, 2), np.nan)
    full = np.zeros(b, dtype=bool)
    if "future" not in rows.values or "future_valid" not in rows.values:
        return end, heading, full
    off, voff = rows.offsets["future"], rows.offsets["future_valid"]
    has = (off[1:] > off[:-1]) & (voff[1:] > voff[:-1])  # null futures have no items
    idx = np.flatnonzero(has)
    fut = rows.values["future"][off[:-1][has]].astype(np.float64)  # AGENT = first actor
    full[idx] = rows.values["future_valid"][voff[:-1][has]].all(axis=1)
    last = fut[:, -1]
    prev = np.concatenate([np.zeros((len(fut), 1, 2)), fut[:, :-1]], axis=1)  # (b, 30, 2)
    far = np.linalg.norm(last[:, None, :] - prev, axis=-1) >= max(heading_baseline, 1e-9)
    far[:, 0] = True  # the origin is the fallback
    j = far.shape[1] - 1 - np.argmax(far[:, ::-1], axis=1)  # latest far-enough point
    vec = last - prev[np.arange(len(fut)), j]
    still = np.linalg.norm(vec, axis=1) <= 1e-9
    vec[still] = (1.0, 0.0)
    end[idx], heading[idx] = last, vec
    end[~full] = np.nan
    heading[~full] = np.nan
    return end, heading, full


def _split_folder(shards_dir: Path, split: str) -> list[Path]:
    folder = shards_dir / split
    if not folder.is_dir():
        raise DataError(folder, f"no {split} shards (run `ssl-lanes preprocess` first)")
    paths = shard_paths(folder)
    if not paths and not (folder / "report.json").exists():
        raise DataError(folder, "no part-*.parquet shard files and no preprocess report")
    return paths


def scan_split(folder: str | Path, params: ManeuverLabelsParams, split: str = "",
               progress: bool = False) -> SplitScan:
    """Endpoints and lane-change flags of every scene of one split folder."""
    folder = Path(folder)
    split = split or folder.name
    paths = _split_folder(folder.parent, folder.name)
    try:
        total = sum(pq.ParquetFile(p).metadata.num_rows for p in paths)
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(folder, f"unreadable shard file ({exc})") from None
    seq_ids, ends, lcs = [], [], []
    with tqdm(total=total, desc=f"maneuvers {split}", unit="scene", disable=not progress,
              smoothing=0.05) as bar:
        for path in paths:
            # futures first: the lane graph is read only where some AGENT has a full future
            heads = [agent_futures(r, params.heading_baseline)
                     for r in iter_shard(path, FUTURE_COLUMNS)]
            graphs = (iter_shard(path, COLUMNS) if any(f.any() for _, _, f in heads)
                      else iter_shard(path, ()))
            for (end, heading, full), rows in zip(heads, graphs, strict=True):
                lc = np.zeros(len(rows), dtype=bool)
                for i in np.flatnonzero(full):
                    lc[i] = lane_change_rule(rows.scene(int(i)), end[i], heading[i], params)
                seq_ids.append(rows.seq_id.astype(np.int64))
                ends.append(end)
                lcs.append(lc)
                bar.update(len(rows))
    return SplitScan(
        split=split,
        seq_id=np.concatenate(seq_ids) if seq_ids else np.zeros(0, dtype=np.int64),
        endpoint=np.concatenate(ends) if ends else np.zeros((0, 2)),
        lane_change=np.concatenate(lcs) if lcs else np.zeros(0, dtype=bool),
    )


def fit_maneuvers(train_shard_dir: str | Path, params: ManeuverLabelsParams,
                  progress: bool = False) -> ManeuverModel:
    """Fit the model on the train split folder (`<shards>/train`)."""
    scan = scan_split(train_shard_dir, params, "train", progress)
    _check_train(scan, train_shard_dir)
    return fit_endpoints(scan.endpoint, params, train_shard_dir)


def _check_train(scan: SplitScan, where: str | Path) -> None:
    if not np.isfinite(scan.endpoint).all(axis=1).any():
        raise DataError(where, f"no usable train scene: none of {len(scan)} scenes has a fully "
                               "valid AGENT future")


# ---------------------------------------------------------------------------------------------
# outputs


def labels_table(scan: SplitScan, labels: np.ndarray, groups: np.ndarray,
                 truth: np.ndarray | None = None) -> pa.Table:
    """The split's output table, sorted by seq_id; `truth` (per scan row, -1 = unknown)."""
    order = np.argsort(scan.seq_id, kind="stable")
    e = scan.endpoint[order].astype(np.float32)
    truth = np.full(len(scan), NONE) if truth is None else truth
    return pa.Table.from_arrays(
        [pa.array(scan.seq_id[order], pa.int64()), pa.array(labels[order], pa.int8()),
         pa.array(groups[order], pa.int8()), pa.array(e[:, 0], pa.float32()),
         pa.array(e[:, 1], pa.float32()), pa.array(scan.lane_change[order], pa.bool_()),
         pa.array(truth[order], pa.int8())],
        schema=OUTPUT_SCHEMA)


def _write_parquet(path: Path, table: pa.Table) -> None:
    atomic_write(path, lambda f: pq.write_table(
        table, f, compression="zstd", compression_level=3, use_dictionary=False,
        write_statistics=False, row_group_size=max(1, table.num_rows)))


def read_ground_truth(path: str | Path) -> dict[str, dict[int, int]]:
    """`ground_truth.csv` of a synthetic root → split → seq_id → Maneuver code."""
    path = Path(path)
    codes = {name: i for i, name in enumerate(CLASS_NAMES)}
    out: dict[str, dict[int, int]] = {}
    try:
        with path.open(newline="") as f:
            for line, row in enumerate(csv.DictReader(f), start=2):
                try:
                    out.setdefault(row["split"], {})[int(row["seq_id"])] = codes[row["maneuver"]]
                except (KeyError, ValueError, TypeError):
                    raise DataError(path, f"line {line}: expected split,seq_id,city,maneuver "
                                          f"with a known maneuver, got {row}") from None
    except OSError as exc:
        raise DataError(path, f"cannot read ({exc})") from None
    return out


def agreement(true: np.ndarray, pred: np.ndarray) -> dict:
    """Accuracy, 6 × 6 confusion (rows true, columns predicted, Maneuver code order), recall and
    precision per class, and the majority-class baseline, over rows where both are labelled."""
    k = len(CLASS_NAMES)
    true, pred = np.asarray(true), np.asarray(pred)
    ok = (true >= 0) & (pred >= 0)
    t, p = true[ok].astype(np.int64), pred[ok].astype(np.int64)
    cm = np.bincount(t * k + p, minlength=k * k).reshape(k, k)
    n = int(cm.sum())
    rows, cols = cm.sum(axis=1), cm.sum(axis=0)

    def ratio(a: int, b: int) -> float | None:
        return round(a / b, 4) if b else None

    return {
        "scenes": n,
        "accuracy": ratio(int(np.trace(cm)), n),
        "majority_baseline": ratio(int(rows.max()) if n else 0, n),
        "classes": list(CLASS_NAMES),
        "confusion": cm.tolist(),
        "recall": {c: ratio(int(cm[i, i]), int(rows[i])) for i, c in enumerate(CLASS_NAMES)},
        "precision": {c: ratio(int(cm[i, i]), int(cols[i])) for i, c in enumerate(CLASS_NAMES)},
    }


def _counts(labels: np.ndarray) -> dict[str, int]:
    out = {c: int((labels == i).sum()) for i, c in enumerate(CLASS_NAMES)}
    out["none"] = int((labels == NONE).sum())
    return out


def _figure(path: Path, scan: SplitScan, labels: np.ndarray, model: ManeuverModel,
            params: ManeuverLabelsParams, confusion: dict | None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ok = labels >= 0
    e, lab = scan.endpoint[ok], labels[ok]
    if len(e) > params.figure_points:
        pick = np.sort(np.random.default_rng(params.seed).choice(len(e), params.figure_points,
                                                                 replace=False))
        e, lab = e[pick], lab[pick]
    colours = ("tab:green", "tab:blue", "tab:red", "tab:purple", "tab:orange", "tab:gray")
    panels = 2 if confusion is not None else 1
    fig = Figure(figsize=(7.0 * panels, 6.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, panels, 1)
    size = float(np.clip(3000.0 / max(len(e), 1), 1.0, 25.0))
    for code, name in enumerate(CLASS_NAMES):
        m = lab == code
        ax.scatter(e[m, 0], e[m, 1], s=size, c=colours[code], alpha=0.5, linewidths=0,
                   label=f"{name} ({int(m.sum())})", rasterized=True)
    cen = [(model.longitudinal, LONGITUDINAL), (model.lateral, LATERAL)]
    for centres, names in cen:
        for (x, y), m in zip(centres, names, strict=True):
            ax.scatter([x], [y], marker="X", s=120, c=colours[int(m)], edgecolors="black")
            ax.annotate(m.name.lower(), (x, y), textcoords="offset points", xytext=(6, 6),
                        fontsize=8)
    r = float(np.nanmax(np.abs(e))) if len(e) else 1.0
    a = math.radians(model.lateral_angle_deg)
    for sgn in (1, -1):
        ax.plot([0, r * math.cos(a)], [0, sgn * r * math.sin(a)], "k--", lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("endpoint x (m, AGENT heading)")
    ax.set_ylabel("endpoint y (m, left)")
    ax.set_title(f"train AGENT endpoints at 3 s (n={int(ok.sum())}), centres ×, "
                 f"±{model.lateral_angle_deg:g}°", fontsize=9)
    ax.legend(fontsize=7, markerscale=3, loc="best")
    if confusion is not None:
        ax2 = fig.add_subplot(1, 2, 2)
        cm = np.array(confusion["confusion"], dtype=float)
        norm = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
        ax2.imshow(norm, cmap="Blues", vmin=0, vmax=1)
        for i in range(cm.shape[0]):
            for j in range(cm.shape[1]):
                ax2.text(j, i, f"{int(cm[i, j])}", ha="center", va="center", fontsize=8,
                         color="white" if norm[i, j] > 0.5 else "black")
        ticks = range(len(CLASS_NAMES))
        ax2.set_xticks(ticks, CLASS_NAMES, rotation=45, ha="right", fontsize=8)
        ax2.set_yticks(ticks, CLASS_NAMES, fontsize=8)
        ax2.set_xlabel("pseudo-label")
        ax2.set_ylabel("true (ground_truth.csv)")
        ax2.set_title(f"train agreement: accuracy {confusion['accuracy']}", fontsize=9)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", metadata={"Software": None}))


def run_maneuvers(shards_dir: str | Path, out_dir: str | Path,
                  dataset_root: str | Path | None = None,
                  params: ManeuverLabelsParams | None = None, splits: Iterable[str] = SPLITS,
                  progress: bool = True) -> dict:
    """Fit on `shards_dir/train`, label every split, write `out_dir`; return the metrics."""
    params = params or ManeuverLabelsParams()
    start = time.perf_counter()
    shards_dir, out = Path(shards_dir), Path(out_dir)
    splits = list(dict.fromkeys(["train", *splits]))
    for split in splits:  # fail before any work if a split is missing
        _split_folder(shards_dir, split)
    scans = {s: scan_split(shards_dir / s, params, s, progress) for s in splits}
    scan_seconds = time.perf_counter() - start
    _check_train(scans["train"], shards_dir / "train")
    model = fit_endpoints(scans["train"].endpoint, params, shards_dir / "train")

    truth = None
    if dataset_root is not None and (Path(dataset_root) / GROUND_TRUTH_FILE).exists():
        truth = read_ground_truth(Path(dataset_root) / GROUND_TRUTH_FILE)

    metrics: dict = {"fit_seconds": model.fit_seconds, "scan_seconds": round(scan_seconds, 3),
                     "splits": {}}
    with atomic_folder(out) as tmp:  # the label folder is one unit: old or new, never a mix
        train_labels, train_agreement = None, None
        for split, scan in scans.items():
            labels, groups = model.assign(scan.endpoint, scan.lane_change)
            true = None
            if truth is not None:
                known = truth.get(split, {})
                true = np.array([known.get(int(s), NONE) for s in scan.seq_id], dtype=np.int64)
            _write_parquet(tmp / f"{split}.parquet", labels_table(scan, labels, groups, true))
            m: dict = {"scenes": len(scan), "labelled": int((labels >= 0).sum()),
                       "counts": _counts(labels),
                       "groups": {GROUP_NAMES[g]: int((groups == g).sum()) for g in (0, 1)},
                       "lane_change_rule": int(scan.lane_change.sum())}
            if true is not None and split != "test":
                m["missing_ground_truth"] = int((true == NONE).sum())
                m["agreement"] = agreement(true, labels)
            metrics["splits"][split] = m
            if split == "train":
                train_labels, train_agreement = labels, m.get("agreement")

        atomic_write_json(tmp / CENTRES_FILE, model.centres_json())
        report = dict(model.report)
        report["train_scenes"] = len(scans["train"])
        report["train_assigned"] = metrics["splits"]["train"]["counts"]
        atomic_write_json(tmp / FIT_REPORT_FILE, report)
        if params.figure:
            _figure(tmp / FIGURE_FILE, scans["train"], train_labels, model, params,
                    train_agreement)
    metrics["params"] = asdict(params)
    metrics["seconds"] = round(time.perf_counter() - start, 3)
    return metrics


def summary(metrics: dict) -> dict:
    """The few numbers of `run_maneuvers`' metrics worth a column in `dvc exp show`
    (`results/maneuvers.json`); the full metrics are the report."""
    out = {"fit_seconds": metrics["fit_seconds"], "seconds": metrics["seconds"]}
    for split, m in metrics["splits"].items():
        out[f"{split}_labelled"] = m["labelled"]
        if "agreement" in m:
            out[f"{split}_agreement"] = m["agreement"]["accuracy"]
            out[f"{split}_majority_baseline"] = m["agreement"]["majority_baseline"]
    return out
