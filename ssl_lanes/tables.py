"""The paper's tables, one command each: `tables/<name>.yaml` specs run as DVC experiments.

A spec lists rows; each row is a name, `-S`-style param overrides (`key=value`, applied by DVC
to params.yaml exactly as `dvc exp run -S` does) and the paper's numbers for that row, stored as
the paper prints them (miss rates in percent; the spec's `percent` list names them).

- `run_table`: every row × seed as one DVC experiment named `<table>-<row>-s<seed>`, run with
  `dvc exp run --temp` (one at a time; the workspace is untouched), or with `--jobs J > 1` the
  first one that way and the rest through `dvc exp run --queue` + `dvc queue start -j J`. The
  first experiment computes the data stages; the others restore them from DVC's run-cache.
  Experiments already present on the current commit with the same params are not re-run. An
  experiment DVC still lists as running but whose processes are dead (a killed `table run` or
  `dvc exp run`) is cleaned up (`recover_stale`) and run again.
- `render_table`: mean ± std over seeds per row and metric from a `dvc exp show --json`
  document, the paper's number beside it, and Δ against the row's reference row with a 95 %
  t interval paired by seed.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import yaml

from .errors import ConfigError, SSLLanesError
from .files import atomic_write_bytes, pid_alive
from .params import load_params
from .user_files import expect, read_json, read_yaml

#: Spec folder, relative to the project root (the folder holding dvc.yaml and params.yaml).
TABLES_DIR = "tables"
#: DVC's parameter file: the experiments' params are this file with the overrides applied.
PARAMS_FILE = "params.yaml"
#: Where `run_table` keeps each experiment's full DVC output (git-ignored by DVC).
LOG_DIR = ".dvc/tmp/ssl-lanes-tables"
#: DVC's experiment temp folder (temp workspaces, run info).
EXPS_TMP = ".dvc/tmp/exps"

_SPEC_KEYS = {"title", "description", "source", "metrics", "percent", "reference", "rows"}
_ROW_KEYS = {"name", "label", "set", "paper", "reference", "note"}
_NAME = re.compile(r"[a-z0-9]+(?:[.-][a-z0-9]+)*")
_KEY = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
_EXP = re.compile(r"(?P<table>.+)-s(?P<seed>\d+)")


# ---------------------------------------------------------------------------------------------
# Specs


@dataclass(frozen=True)
class Row:
    """One table row: a DVC experiment per seed with `overrides` applied to params.yaml."""

    name: str
    label: str
    overrides: tuple[str, ...]
    paper: dict[str, float] = field(default_factory=dict)  # as the paper prints them
    reference: str | None = None  # row-level reference (else the table's)
    note: str = ""


@dataclass(frozen=True)
class TableSpec:
    name: str
    path: Path
    title: str
    description: str
    source: str
    metrics: tuple[str, ...]
    percent: frozenset[str]  # metrics stored as fractions, shown (and printed by the paper) in %
    reference: str | None
    rows: tuple[Row, ...]

    def row(self, name: str) -> Row:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def reference_of(self, row: Row) -> str | None:
        """The row Δ is measured against; None for a reference row itself (no Δ)."""
        ref = row.reference or self.reference
        return None if ref == row.name else ref

    def exp_name(self, row: Row, seed: int) -> str:
        return f"{self.name}-{row.name}-s{seed}"


def override_key(text: str, where: str) -> str:
    """The dotted key of a plain `key=value` override (no Hydra `+`, `~`, sweeps)."""
    key, sep, _ = text.partition("=")
    if not sep or not _KEY.fullmatch(key):
        raise ConfigError(f"{where}: {text!r} is not a key=value override")
    return key


def _str_list(value: Any, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{where}: expected a list of strings, got {value!r}")
    return tuple(value)


def load_spec(path: str | Path) -> TableSpec:
    """Parse and check one spec file; every problem is a `ConfigError` naming the file."""
    path = Path(path)
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    unknown = sorted(set(raw) - _SPEC_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {', '.join(map(str, unknown))}")
    for key in ("title", "description", "metrics", "rows"):
        if key not in raw:
            raise ConfigError(f"{path}: missing key {key!r}")
    name = path.stem
    if not _NAME.fullmatch(name):
        raise ConfigError(f"{path}: table name {name!r} must be lower-case letters, digits, . -")
    metrics = _str_list(raw["metrics"], f"{path}: metrics")
    percent = frozenset(_str_list(raw.get("percent", []), f"{path}: percent"))
    if not metrics or len(set(metrics)) != len(metrics) or not percent <= set(metrics):
        raise ConfigError(f"{path}: metrics must be distinct and include every percent metric")
    if not isinstance(raw["rows"], list) or not raw["rows"]:
        raise ConfigError(f"{path}: rows must be a non-empty list")
    rows = []
    for i, r in enumerate(raw["rows"]):
        where = f"{path}: rows[{i}]"
        if not isinstance(r, dict):
            raise ConfigError(f"{where}: expected a mapping")
        unknown = sorted(set(r) - _ROW_KEYS)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}")
        rname = r.get("name")
        if not isinstance(rname, str) or not _NAME.fullmatch(rname):
            raise ConfigError(f"{where}: name must be lower-case letters, digits, . - "
                              f"(it is part of the experiment name), got {rname!r}")
        where = f"{path}: row {rname}"
        sets = _str_list(r.get("set", []), f"{where}: set")
        keys = [override_key(s, f"{where}: set") for s in sets]
        if len(set(keys)) != len(keys) or "train.seed" in keys:
            raise ConfigError(f"{where}: set names a key twice or sets train.seed (the seeds do)")
        paper = r.get("paper") or {}
        if not isinstance(paper, dict) or not all(
                k in metrics and isinstance(v, (int, float)) and not isinstance(v, bool)
                for k, v in paper.items()):
            raise ConfigError(f"{where}: paper must map table metrics to numbers, got {paper!r}")
        for key in ("label", "note", "reference"):
            if r.get(key) is not None and not isinstance(r[key], str):
                raise ConfigError(f"{where}: {key} must be a string")
        rows.append(Row(name=rname, label=r.get("label") or rname, overrides=sets,
                        paper={k: float(v) for k, v in paper.items()},
                        reference=r.get("reference"), note=r.get("note") or ""))
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: row names must be distinct")
    reference = raw.get("reference")
    if reference is not None and not isinstance(reference, str):
        raise ConfigError(f"{path}: reference must be a row name, got {reference!r}")
    refs = {r.reference for r in rows if r.reference} | ({reference} if reference else set())
    if not refs:
        raise ConfigError(f"{path}: name a reference row (table-level or per row) for Δ")
    missing = sorted(x for x in refs if not isinstance(x, str) or x not in names)
    if missing:
        raise ConfigError(f"{path}: reference {missing[0]!r} is not a row of the table")
    return TableSpec(name=name, path=path, title=str(raw["title"]),
                     description=str(raw["description"]), source=str(raw.get("source", "")),
                     metrics=metrics, percent=percent, reference=reference, rows=tuple(rows))


def list_specs(tables_dir: str | Path = TABLES_DIR) -> list[TableSpec]:
    folder = Path(tables_dir)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such folder of table specs")
    return [load_spec(p) for p in sorted(folder.glob("*.yaml"))]


def select_rows(spec: TableSpec, names: Sequence[str]) -> TableSpec:
    """The spec with only the named rows, plus the reference rows their Δ is measured against
    (so a subset still renders its Δ), in the spec's order."""
    known = {r.name for r in spec.rows}
    if not names:
        raise ConfigError(f"{spec.path}: --rows names no row (rows: {', '.join(sorted(known))})")
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ConfigError(f"{spec.path}: no row {unknown[0]!r} (rows: {', '.join(sorted(known))})")
    keep = set(names)
    keep |= {ref for r in spec.rows if r.name in keep and (ref := spec.reference_of(r))}
    return dataclasses.replace(spec, rows=tuple(r for r in spec.rows if r.name in keep))


def find_spec(name: str, tables_dir: str | Path = TABLES_DIR) -> TableSpec:
    path = Path(tables_dir) / f"{name}.yaml"
    if not path.exists():
        known = ", ".join(p.stem for p in sorted(Path(tables_dir).glob("*.yaml"))) or "none"
        raise ConfigError(f"{path}: no such table (known: {known})")
    return load_spec(path)


# ---------------------------------------------------------------------------------------------
# Params: the overrides applied exactly as `dvc exp run -S` applies them


def read_params_file(path: str | Path) -> dict:
    """params.yaml as DVC reads it (the form `dvc exp show --json` reports); a file that is not
    a readable YAML mapping is a `ConfigError` naming it."""
    from dvc.exceptions import DvcException
    from dvc.utils.serialize import load_yaml

    if not isinstance(read_yaml(path), dict):  # encoding, nesting, syntax: one line
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        data = load_yaml(str(path))
    except DvcException as exc:
        raise ConfigError(f"{path}: {' '.join(str(exc).split())}") from None
    return json.loads(json.dumps(data))  # plain dicts/lists, as after a JSON round trip


def _has_key(params: dict, key: str) -> bool:
    node: Any = params
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def apply_overrides(params: dict, overrides: Sequence[str], where: str,
                    validate: bool = True) -> dict:
    """`params` with `overrides` applied by DVC's own `-S` code (Hydra grammar, struct mode), then
    (`validate`) checked by the project's typed params (`load_params`). Raises `ConfigError`
    naming `where` and the override for a key params.yaml lacks, an unparsable value or an
    invalid param."""
    from dvc.exceptions import InvalidArgumentError
    from dvc.utils.hydra import apply_overrides as dvc_apply_overrides

    for text in overrides:
        key = override_key(text, where)
        if not _has_key(params, key):
            raise ConfigError(f"{where}: -S {text}: params.yaml has no key {key}")
    with tempfile.TemporaryDirectory(prefix="ssl-lanes-table-") as tmp:
        path = Path(tmp) / PARAMS_FILE
        path.write_text(yaml.safe_dump(params, sort_keys=False))
        try:
            dvc_apply_overrides(str(path), list(overrides))
        except InvalidArgumentError as exc:
            cause = str(exc.__cause__ or exc).splitlines()[0]
            raise ConfigError(f"{where}: -S {' -S '.join(overrides)}: {cause}") from None
        try:
            if validate:
                load_params(path)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {str(exc).replace(str(path), 'params')}") from None
        return read_params_file(path)


# ---------------------------------------------------------------------------------------------
# `dvc exp show --json`


@dataclass(frozen=True)
class ExpRecord:
    name: str
    rev: str
    baseline: str  # the commit the experiment is based on
    baseline_name: str
    params: dict
    metrics: dict[str, float] | None  # evaluate metrics; None when missing or failed
    state: str  # done | queued | running | failed
    executor: str = ""  # where a queued or running one runs: tempdir | dvc-task | workspace


def _mapping(value: Any, where: str) -> dict:
    """`value` as a mapping ({} for a missing one, null)."""
    return {} if value is None else expect(value, dict, where)


def parse_exp_show(doc: Any, where: str = "dvc exp show --json") -> dict[str, ExpRecord]:
    """Experiments by name from a `dvc exp show --json` document (the first baseline listed
    wins when a name repeats, i.e. the current commit's). A document of another shape is a
    `ConfigError` naming `where` and the entry."""
    expect(doc, list, where)
    out: dict[str, ExpRecord] = {}
    for i, entry in enumerate(doc):
        at = f"{where}: [{i}]"
        expect(entry, dict, at)
        if entry.get("rev") == "workspace":
            continue
        for j, exp in enumerate(expect(entry.get("experiments") or [], list,
                                       f"{at}.experiments")):
            at_exp = f"{at}.experiments[{j}]"
            expect(exp, dict, at_exp)
            revs = expect(exp.get("revs") or [], list, f"{at_exp}.revs")
            if not revs:
                continue
            rev = expect(revs[0], dict, f"{at_exp}.revs[0]")
            name = expect(rev.get("name") or exp.get("name") or "", str, f"{at_exp}: name")
            if not name or name in out:
                continue
            data = _mapping(rev.get("data"), f"{at_exp}: data")
            params_files = _mapping(data.get("params"), f"{at_exp}: data.params")
            params = _mapping(_mapping(params_files.get(PARAMS_FILE), f"{at_exp}: params")
                              .get("data"), f"{at_exp}: params")
            executor = _mapping(exp.get("executor"), f"{at_exp}: executor")
            state = expect(executor.get("state") or "done", str, f"{at_exp}: executor.state")
            state = "done" if state == "success" else state
            metrics = None
            evaluate = params.get("evaluate")
            ev_out = evaluate.get("out") if isinstance(evaluate, dict) else None
            ev_out = ev_out if isinstance(ev_out, str) else "results/evaluate"
            m = _mapping(_mapping(data.get("metrics"), f"{at_exp}: metrics")
                         .get(f"{ev_out}/metrics.json"), f"{at_exp}: metrics").get("data")
            if isinstance(m, dict) and state == "done" and not rev.get("error"):
                metrics = {k: float(v) for k, v in m.items()
                           if isinstance(v, (int, float)) and not isinstance(v, bool)}
            out[name] = ExpRecord(name=name, rev=str(rev.get("rev")),
                                  baseline=str(entry.get("rev")),
                                  baseline_name=str(entry.get("name") or ""),
                                  params=params, metrics=metrics, state=state,
                                  executor=str(executor.get("name") or ""))
    return out


def _dvc(*args: str) -> list[str]:
    return [sys.executable, "-m", "dvc", *args]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.setdefault("DVC_NO_ANALYTICS", "1")
    return env


def dvc_exp_show(cwd: str | Path = ".", rev: str | None = None) -> Any:
    """`dvc exp show --json` of the current commit's experiments (or of commit `rev`'s)."""
    args = ["exp", "show", "--json"] + (["--rev", rev] if rev else [])
    res = subprocess.run(_dvc(*args), cwd=cwd, env=_env(), text=True, capture_output=True)
    if res.returncode != 0:
        tail = (res.stderr.strip().splitlines() or ["no output"])[-1]
        raise ConfigError(f"dvc exp show --json failed: {tail}")
    try:
        return json.loads(res.stdout)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"dvc exp show --json: not JSON ({exc})") from None


# ---------------------------------------------------------------------------------------------
# Statistics


@dataclass(frozen=True)
class Summary:
    n: int
    mean: float
    std: float | None  # sample std (ddof = 1); None for one seed


@dataclass(frozen=True)
class Delta:
    n: int  # seeds present in both rows
    mean: float
    lo: float | None  # 95 % t interval of the paired mean difference; None for n = 1
    hi: float | None


def summarize(values: Sequence[float]) -> Summary:
    n = len(values)
    mean = math.fsum(values) / n
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return Summary(n, mean, std)


def paired_delta(row: dict[int, float], ref: dict[int, float], level: float = 0.95
                 ) -> Delta | None:
    """Mean of row − reference over the seeds both have, with a t interval (n − 1 dof)."""
    from scipy import stats

    seeds = sorted(set(row) & set(ref))
    if not seeds:
        return None
    s = summarize([row[k] - ref[k] for k in seeds])
    if s.std is None:
        return Delta(s.n, s.mean, None, None)
    half = float(stats.t.ppf(0.5 + level / 2, s.n - 1)) * s.std / math.sqrt(s.n)
    return Delta(s.n, s.mean, s.mean - half, s.mean + half)


# ---------------------------------------------------------------------------------------------
# Rendering


@dataclass(frozen=True)
class Cell:
    summary: Summary | None
    paper: float | None
    delta: Delta | None
    values: dict[int, float] = field(default_factory=dict)  # per seed (MR in percent)


@dataclass(frozen=True)
class RenderedRow:
    row: Row
    reference: str | None
    seeds: tuple[int, ...]  # seeds with metrics
    missing: tuple[int, ...]  # expected seeds without (not run, failed, or stale params)
    stale: tuple[int, ...]  # seeds whose experiment's params differ from the spec's
    cells: dict[str, Cell]


@dataclass(frozen=True)
class TableResult:
    spec: TableSpec
    seeds: tuple[int, ...]
    rows: tuple[RenderedRow, ...]
    header: dict[str, str]


def _value(metrics: dict[str, float], metric: str, spec: TableSpec) -> float | None:
    v = metrics.get(metric)
    if v is None:
        return None
    return 100.0 * v if metric in spec.percent else v


def _matches(exp: ExpRecord, row: Row, seed: int) -> bool:
    """Whether the experiment's params already carry the row's overrides and seed."""
    try:
        applied = apply_overrides(exp.params, [*row.overrides, f"train.seed={seed}"], exp.name,
                                  validate=False)
    except ConfigError:
        return False
    return applied == exp.params


def _header(records: Iterable[ExpRecord]) -> dict[str, str]:
    dataset, steps, batch, rev = set(), set(), set(), set()
    def section(params: dict, key: str) -> dict:
        value = params.get(key)
        return value if isinstance(value, dict) else {}

    for e in records:
        p = e.params
        data, synth, train = section(p, "data"), section(p, "synth"), section(p, "train")
        if data.get("root") == synth.get("out"):
            counts = "/".join("preset" if synth.get(s) is None else str(synth.get(s))
                              for s in ("train", "val", "test"))
            dataset.add(f"synthetic (profile {synth.get('profile')}, seed {synth.get('seed')}, "
                        f"train/val/test sequences {counts})")
        else:
            dataset.add(f"Argoverse v1 at {data.get('root')}")
        epochs = train.get("epochs")
        epochs = epochs if isinstance(epochs, (int, float)) and not isinstance(epochs, bool) else 0
        steps.add(f"{epochs} epochs" if epochs > 0 else str(train.get("steps")))
        batch.add(str(train.get("batch_size")))
        rev.add(f"{e.baseline[:7]}" + (f" ({e.baseline_name})" if e.baseline_name else ""))

    def one(values: set[str]) -> str:
        return " | ".join(sorted(values)) if len(values) == 1 else "mixed: " + " | ".join(
            sorted(values))

    return {"dataset": one(dataset), "steps": one(steps), "batch": one(batch),
            "revision": one(rev)}


def table_result(spec: TableSpec, doc: Any, seeds: int | None = None,
                 exps: dict[str, ExpRecord] | None = None) -> TableResult:
    """Per-row, per-metric mean ± std, paper number and paired Δ from `dvc exp show --json`
    (or from `exps`, e.g. a records file's, when given)."""
    exps = parse_exp_show(doc) if exps is None else exps
    found: dict[str, dict[int, ExpRecord]] = {r.name: {} for r in spec.rows}
    for name, e in exps.items():
        for r in spec.rows:
            m = _EXP.fullmatch(name)
            if m and m.group("table") == f"{spec.name}-{r.name}":
                found[r.name][int(m.group("seed"))] = e
    expected = (tuple(range(seeds)) if seeds else
                tuple(sorted({s for per in found.values() for s in per})))
    good: dict[str, dict[int, ExpRecord]] = {}
    stale: dict[str, tuple[int, ...]] = {}
    for r in spec.rows:
        ok, bad = {}, []
        for s, e in sorted(found[r.name].items()):
            if s not in expected or e.metrics is None:
                continue
            if _matches(e, r, s):
                ok[s] = e
            else:
                bad.append(s)
        good[r.name], stale[r.name] = ok, tuple(bad)
    if not any(good.values()):
        raise ConfigError(f"{spec.path}: no finished experiment of table {spec.name} on this "
                          f"commit; run `ssl-lanes table run {spec.name}` first")
    values = {r.name: {m: {s: v for s, e in good[r.name].items()
                           if (v := _value(e.metrics or {}, m, spec)) is not None}
                       for m in spec.metrics} for r in spec.rows}
    rows = []
    for r in spec.rows:
        ref = spec.reference_of(r)
        cells = {}
        for m in spec.metrics:
            vals = values[r.name][m]
            summary = summarize([vals[s] for s in sorted(vals)]) if vals else None
            delta = paired_delta(vals, values[ref][m]) if ref else None
            cells[m] = Cell(summary, r.paper.get(m), delta, dict(sorted(vals.items())))
        rows.append(RenderedRow(row=r, reference=ref, seeds=tuple(sorted(good[r.name])),
                                missing=tuple(s for s in expected if s not in good[r.name]),
                                stale=stale[r.name], cells=cells))
    header = _header(e for per in good.values() for e in per.values())
    return TableResult(spec, expected, tuple(rows), header)


def _col(spec: TableSpec, metric: str) -> str:
    return f"{metric}_pct" if metric in spec.percent else metric


def render_csv(res: TableResult) -> str:
    """One line per row; numbers at full precision, MR columns (`*_pct`) in percent."""
    spec = res.spec
    head = ["table", "row", "label", "reference", "seeds", "missing_seeds"]
    for m in spec.metrics:
        c = _col(spec, m)
        head += [f"{c}_mean", f"{c}_std", f"{c}_paper", f"{c}_delta", f"{c}_delta_lo",
                 f"{c}_delta_hi"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)

    def num(x: float | None) -> str:
        return "" if x is None else repr(float(x))

    for rr in res.rows:
        line = [spec.name, rr.row.name, rr.row.label, rr.reference or "", len(rr.seeds),
                ";".join(map(str, rr.missing))]
        for m in spec.metrics:
            c = rr.cells[m]
            s, d = c.summary, c.delta
            line += [num(s and s.mean), num(s and s.std), num(c.paper), num(d and d.mean),
                     num(d and d.lo), num(d and d.hi)]
        w.writerow(line)
    return buf.getvalue()


def _fmt(x: float, digits: int, sign: bool = False) -> str:
    text = f"{x:+.{digits}f}" if sign else f"{x:.{digits}f}"
    return text.replace("-", "−")


def render_md(res: TableResult) -> str:
    """Markdown for docs/results/: header, one line per row, notes."""
    spec = res.spec
    digits = {m: 2 if m in spec.percent else 3 for m in spec.metrics}
    out = [f"## {spec.title}", "", spec.description, ""]
    h = res.header
    seeds = f"{len(res.seeds)} (train.seed {', '.join(map(str, res.seeds))})"
    out += [f"- Dataset: {h['dataset']}", f"- Training steps: {h['steps']}; batch: {h['batch']}",
            f"- Git revision: {h['revision']}", f"- Seeds: {seeds}",
            f"- Paper: {spec.source or 'none'}", ""]
    cols = ["Row", "Seeds"]
    for m in spec.metrics:
        unit = " (%)" if m in spec.percent else ""
        cols += [f"{m}{unit}", "paper", "Δ (95 % CI)"]
    out += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for rr in res.rows:
        n = f"{len(rr.seeds)}/{len(res.seeds)}"
        if rr.missing:
            n += f" (missing s{', s'.join(map(str, rr.missing))})"
        label = rr.row.label.replace("|", "\\|")
        line = [label + (" (reference)" if rr.reference is None else ""), n]
        for m in spec.metrics:
            c, k = rr.cells[m], digits[m]
            s = c.summary
            line.append("—" if s is None else _fmt(s.mean, k) + (
                "" if s.std is None else f" ± {_fmt(s.std, k)}"))
            line.append("—" if c.paper is None else f"{c.paper:.2f}")
            d = c.delta
            if d is None:
                line.append("—")
            elif d.lo is None or d.hi is None:
                line.append(f"{_fmt(d.mean, k, True)} (n = 1)")
            else:
                line.append(f"{_fmt(d.mean, k, True)} [{_fmt(d.lo, k, True)}, "
                            f"{_fmt(d.hi, k, True)}]")
        out.append("| " + " | ".join(line) + " |")
    refs = sorted({rr.reference for rr in res.rows if rr.reference})
    out += ["", f"Mean ± sample std over seeds. Δ = row − reference ({', '.join(refs)}), "
            "paired by seed, with a 95 % t interval (n − 1 degrees of freedom). Paper numbers "
            "as printed" + (" (miss rates in percent)." if spec.percent else ".")]
    for rr in res.rows:
        if rr.stale:
            out.append(f"- {rr.row.label}: experiment(s) for seed(s) "
                       f"{', '.join(map(str, rr.stale))} have params that differ from the spec "
                       "and are left out; `ssl-lanes table run` re-runs them.")
        if rr.row.note:
            out.append(f"- {rr.row.label}: {rr.row.note}")
    return "\n".join(out) + "\n"


def render_table(spec: TableSpec, doc: Any, fmt: str = "md", seeds: int | None = None,
                 exps: dict[str, ExpRecord] | None = None) -> str:
    res = table_result(spec, doc, seeds, exps)
    if fmt == "md":
        return render_md(res)
    if fmt == "csv":
        return render_csv(res)
    if fmt == "latex":
        from .table_latex import render_latex

        return render_latex(res)
    raise ConfigError(f"unknown table format {fmt!r} (md | csv | latex)")


# ---------------------------------------------------------------------------------------------
# Running


@dataclass(frozen=True)
class Planned:
    name: str
    row: Row
    seed: int
    overrides: tuple[str, ...]  # what `dvc exp run -S` gets, in order
    params: dict  # the experiment's full params


def plan_table(spec: TableSpec, seeds: int, extras: Sequence[str], params: dict,
               validate: bool = True) -> list[Planned]:
    """Every row × seed (seed-major: all rows of seed 0 first), params checked up front
    (`validate=False` skips the typed-params check, for params of another code version)."""
    if seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    extra_keys = {override_key(x, "-S") for x in extras}
    if "train.seed" in extra_keys:
        raise ConfigError("-S train.seed: the table sets train.seed itself (use --seeds)")
    for r in spec.rows:
        clash = sorted(extra_keys & {override_key(x, "") for x in r.overrides})
        if clash:
            raise ConfigError(f"{spec.path}: row {r.name} sets {clash[0]} itself; -S {clash[0]} "
                              "would change what the row means")
    planned = []
    for seed in range(seeds):
        for r in spec.rows:
            over = (f"train.seed={seed}", *r.overrides, *extras)
            where = f"{spec.path}: row {r.name}"
            planned.append(Planned(spec.exp_name(r, seed), r, seed, over,
                                   apply_overrides(params, over, where, validate)))
    return planned


def pending(planned: Sequence[Planned], existing: dict[str, ExpRecord], head: str
            ) -> tuple[list[Planned], list[str]]:
    """(experiments to run, names of finished experiments to replace first): an experiment of
    commit `head` with the same name, the same params and metrics is up to date; one with other
    params is replaced. Raises for a name still queued or running in the DVC queue."""
    todo, replace = [], []
    for p in planned:
        e = existing.get(p.name)
        if e is not None and e.baseline != head:
            e = None
        if e is not None and e.metrics is not None and e.params == p.params:
            continue
        if e is not None and e.state == "queued":
            raise ConfigError(f"experiment {p.name} is queued in the DVC queue; wait for it or "
                              f"remove it with `dvc queue remove {p.name}`")
        if e is not None and e.state == "running":
            how = (f"stop it with `dvc queue kill {p.name}`" if e.executor == "dvc-task" else
                   "stop the `dvc exp run` that runs it")
            raise ConfigError(f"experiment {p.name} is running ({e.executor or 'DVC'}); wait "
                              f"for it or {how}")
        todo.append(p)
        if e is not None and e.state == "done":
            replace.append(p.name)
    return todo, replace


def _pid_file(cwd: Path, name: str) -> Path:
    """Where `run_table` records the pid of the `dvc exp run --temp` running experiment `name`."""
    return cwd / LOG_DIR / f"{name}.pid"


def _temp_run(cwd: Path, rev: str) -> tuple[list[Path], Path | None]:
    """(run-info folders, temp workspace) that DVC keeps for temp experiment `rev` while it runs.

    `dvc exp run --temp` writes its run info (DVC's `ExecutorInfo` JSON, without a pid) to
    `.dvc/tmp/exps/{standalone/run,run}/<rev>/<rev>.run` and builds the workspace under
    `.dvc/tmp/exps/standalone/`; DVC lists the experiment as running while both exist. A
    workspace outside that folder is never returned (so never removed).
    """
    exps = cwd / EXPS_TMP
    folders = [d for d in (exps / "standalone" / "run" / rev, exps / "run" / rev) if d.is_dir()]
    root = None
    for folder in folders:
        try:
            info = json.loads((folder / f"{rev}.run").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(info, dict) and isinstance(info.get("root_dir"), str):
            root = Path(info["root_dir"]).resolve()
    if root is not None and (exps / "standalone").resolve() not in root.parents:
        root = None
    return folders, root


def _live_pids(cwd: Path, name: str, root: Path | None) -> list[int] | None:
    """Live processes of temp experiment `name`: (Linux) each whose working folder is inside its
    workspace `root` (DVC and the stage it runs) or whose command line is a `dvc exp run` of that
    name; elsewhere the pid `run_table` recorded, if alive. None where neither can be read."""
    try:
        recorded: int | None = int(_pid_file(cwd, name).read_text().split()[0])
    except (OSError, ValueError, IndexError):
        recorded = None
    proc = Path("/proc")
    if not (proc / "self" / "cwd").exists():  # not Linux
        return None if recorded is None else [recorded] if pid_alive(recorded) else []
    pids = []
    for entry in proc.iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:  # a zombie has no command line and no working folder: it is not running
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            where = Path(os.readlink(entry / "cwd"))
        except OSError:
            continue
        if (root is not None and (where == root or root in where.parents)) or (
                b"exp" in argv and b"run" in argv and name.encode() in argv):
            pids.append(int(entry.name))
    return sorted(pids)


def recover_stale(cwd: str | Path, existing: dict[str, ExpRecord], names: Iterable[str],
                  head: str) -> tuple[dict[str, ExpRecord], list[str]]:
    """(`existing` without the dead ones, one line per experiment recovered): each experiment of
    `names` on commit `head` that DVC lists as running in a temp workspace but whose processes
    are all dead (its `table run` or `dvc exp run` was killed) has its run info and workspace
    removed, so it runs again. Raises `ConfigError` with the command that stops one still running.
    """
    cwd = Path(cwd)
    kept, lines = dict(existing), []
    for name in names:
        e = existing.get(name)
        if e is None or e.baseline != head or e.state != "running" or e.executor != "tempdir":
            continue
        folders, root = _temp_run(cwd, e.rev)
        pids = _live_pids(cwd, name, root)
        if pids is None:
            raise ConfigError(f"experiment {name} is running in {root or 'a temp workspace'} "
                              "and its process cannot be checked here; wait for it")
        if pids:
            listed = " ".join(map(str, pids))
            raise ConfigError(f"experiment {name} is running (pid {listed}); wait for it or "
                              f"stop it with `kill {listed}`")
        if root is not None:  # the workspace first: without it DVC no longer lists the run
            shutil.rmtree(root, ignore_errors=True)
        for folder in folders:
            shutil.rmtree(folder, ignore_errors=True)
        _pid_file(cwd, name).unlink(missing_ok=True)
        del kept[name]
        lines.append(f"recovered {name}: its dvc exp run is dead (killed?); removed its run "
                     f"info and temp workspace {root or '(gone)'}")
    return kept, lines


_RAN = re.compile(r"^Running stage '([^']+)'")
_CACHED = re.compile(r"^Stage '([^']+)' (?:is cached|didn't change)")


def stages_in_log(text: str) -> tuple[list[str], list[str]]:
    """(stages run, stages restored or unchanged) in a `dvc exp run` output."""
    ran, cached = [], []
    for line in text.splitlines():
        if m := _RAN.match(line):
            ran.append(m.group(1))
        elif m := _CACHED.match(line):
            cached.append(m.group(1))
    return ran, cached


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


class _Progress:
    def __init__(self, total: int, jobs: int, out: TextIO) -> None:
        self.total, self.jobs, self.out = total, jobs, out
        self.t0 = time.monotonic()
        self.started = 0
        self.durations: list[float] = []

    def line(self, text: str) -> None:
        print(f"[{_clock(time.monotonic() - self.t0)}] {text}", file=self.out, flush=True)

    def start(self, name: str) -> None:
        self.started += 1
        self.line(f"started  {self.started}/{self.total} {name}")

    def finish(self, name: str, seconds: float, log: str, ok: bool) -> None:
        self.durations.append(seconds)
        ran, cached = stages_in_log(log)
        left = self.total - len(self.durations)
        mean = math.fsum(self.durations) / len(self.durations)
        eta = f", about {_clock(mean * left / self.jobs)} left" if left else ""
        status = "finished" if ok else "FAILED  "
        self.line(f"{status} {len(self.durations)}/{self.total} {name} in {_clock(seconds)} "
                  f"(ran: {', '.join(ran) or '-'}; from cache: {', '.join(cached) or '-'})"
                  f"{eta}")


def _dirty(cwd: Path) -> list[str]:
    res = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                         text=True, capture_output=True)
    if res.returncode != 0:
        raise ConfigError(f"{cwd}: not a git repository (DVC experiments need one)")
    return [line[3:] for line in res.stdout.splitlines() if line.strip()]


def _head(cwd: Path) -> str:
    res = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, text=True, capture_output=True)
    if res.returncode != 0:
        raise ConfigError(f"{cwd}: no commit yet (DVC experiments need a baseline commit)")
    return res.stdout.strip()


def _run_logged(cmd: list[str], cwd: Path, log: Path, pid_file: Path | None = None) -> int:
    """Run `cmd` with its output in `log`; its pid in `pid_file` while it runs."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        proc = subprocess.Popen(cmd, cwd=cwd, env=_env(), stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        if pid_file is not None:
            atomic_write_bytes(pid_file, f"{proc.pid}\n".encode())
        rc = proc.wait()
    if pid_file is not None:
        pid_file.unlink(missing_ok=True)
    return rc


def _tail(text: str, n: int = 15) -> str:
    """The last `n` lines, a progress bar's carriage-return updates collapsed to the last one."""
    lines = [line.rsplit("\r", 1)[-1] for line in text.strip().split("\n")]
    return "\n".join("    " + line[:200] for line in lines[-n:])


def _exit(rc: int) -> str:
    return f"killed by signal {-rc}" if rc < 0 else f"exit {rc}"


def _queue_status(cwd: Path) -> dict[str, str]:
    """Experiment name → Queued | Running | Success | Failed, from `dvc queue status`."""
    res = subprocess.run(_dvc("queue", "status"), cwd=cwd, env=_env(), text=True,
                         capture_output=True)
    status: dict[str, str] = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 4 and parts[-1] in ("Queued", "Running", "Success", "Failed"):
            status[parts[1]] = parts[-1]
    return status


def run_table(spec: TableSpec, seeds: int, extras: Sequence[str] = (), jobs: int = 1,
              cwd: str | Path = ".", out: TextIO = sys.stdout,
              poll_seconds: float = 5.0, records: str | Path | None = None) -> int:
    """Run the table's missing experiments; 0 when every one finished, 1 otherwise.

    With `records` (a `table_records` file, relative to `cwd`): a row × seed recorded there with
    the same params and code fingerprint is not run again, and every finished experiment of this
    commit is written to it (after each sequential experiment and at the end)."""
    cwd = Path(cwd)
    if jobs < 1:
        raise ConfigError("--jobs must be >= 1")
    dirty = _dirty(cwd)
    if dirty:
        raise ConfigError(f"uncommitted changes to tracked files ({', '.join(dirty[:5])}"
                          f"{', ...' if len(dirty) > 5 else ''}): commit them first, so that "
                          "the table's experiments belong to one git revision")
    head = _head(cwd)
    params = read_params_file(cwd / PARAMS_FILE)
    planned = plan_table(spec, seeds, extras, params)
    planned_all = planned
    recorded: list = []
    seconds: dict[str, float] = {}
    if records is not None:
        from . import table_records as tr

        records_path = cwd / records
        recorded = tr.read_records(records_path)
        code = tr.code_fingerprint(cwd)
        known = {r.name: r for r in recorded if r.code == code}
        planned = [p for p in planned
                   if p.name not in known or known[p.name].params != p.params]

        def save() -> None:
            on_head = {n: e for n, e in parse_exp_show(dvc_exp_show(cwd)).items()
                       if e.baseline == head}
            new = tr.from_experiments(planned_all, on_head, code, seconds)
            tr.write_records(records_path, tr.merge(recorded, new))
    existing, recovered = recover_stale(cwd, parse_exp_show(dvc_exp_show(cwd)),
                                        [p.name for p in planned_all], head)
    todo, replace = pending(planned, existing, head)
    progress = _Progress(len(todo), jobs, out)
    for line in recovered:
        progress.line(line)
    total = len(planned_all)
    progress.line(f"table {spec.name}: {total} experiments ({len(spec.rows)} rows × "
                  f"{seeds} seeds) on {head[:7]}, {total - len(todo)} up to date"
                  + (f" ({total - len(planned)} from {records})" if records is not None else "")
                  + ", "
                  f"{len(todo)} to run" + (f", {jobs} at a time" if jobs > 1 else ""))
    if replace:
        progress.line(f"replacing {len(replace)} experiment(s) whose params differ: "
                      f"{', '.join(replace)}")
        res = subprocess.run(_dvc("exp", "remove", *replace), cwd=cwd, env=_env(), text=True,
                             capture_output=True)
        if res.returncode != 0:
            raise ConfigError(f"dvc exp remove failed: {_tail(res.stderr, 3).strip()}")
    if not todo:
        if records is not None:
            save()
        return 0
    logs = cwd / LOG_DIR

    def run_now(p: Planned) -> bool:
        progress.start(p.name)
        t = time.monotonic()
        cmd = _dvc("exp", "run", "--temp", "-n", p.name)
        for o in p.overrides:
            cmd += ["-S", o]
        rc = _run_logged(cmd, cwd, logs / f"{p.name}.log", _pid_file(cwd, p.name))
        text = (logs / f"{p.name}.log").read_text(errors="replace")
        seconds[p.name] = time.monotonic() - t
        progress.finish(p.name, seconds[p.name], text, rc == 0)
        if rc == 0 and records is not None:
            save()
        if rc != 0:
            progress.line(f"{p.name} failed ({_exit(rc)}); last lines of "
                          f"{logs / (p.name + '.log')}:\n{_tail(text)}")
        return rc == 0

    # The first experiment alone: it computes the data stages that every other one restores from
    # the run-cache (queued experiments started together would each compute them).
    if not run_now(todo[0]):
        return 1
    rest = todo[1:]
    if jobs == 1 or not rest:
        for p in rest:
            if not run_now(p):
                return 1
        return 0
    rc = _run_queued(rest, jobs, cwd, logs, progress, poll_seconds)
    if records is not None:
        save()
    return rc


def _run_queued(todo: list[Planned], jobs: int, cwd: Path, logs: Path, progress: _Progress,
                poll_seconds: float) -> int:
    names = {p.name for p in todo}
    leftover = sorted(n for n, s in _queue_status(cwd).items() if n in names)
    if leftover:  # finished or failed tasks of an earlier run keep their names in the queue
        subprocess.run(_dvc("queue", "remove", *leftover), cwd=cwd, env=_env(),
                       capture_output=True)
    for p in todo:
        cmd = _dvc("exp", "run", "--queue", "-n", p.name)
        for o in p.overrides:
            cmd += ["-S", o]
        res = subprocess.run(cmd, cwd=cwd, env=_env(), text=True, capture_output=True)
        if res.returncode != 0:
            raise SSLLanesError(f"dvc exp run --queue {p.name} failed:\n{_tail(res.stderr)}")
    # Not through a pipe: the worker daemons it spawns inherit its stdout and stderr, and reading
    # a pipe to EOF would wait for them to exit.
    start_log = logs / "queue-start.log"
    if _run_logged(_dvc("queue", "start", "-j", str(jobs)), cwd, start_log) != 0:
        raise SSLLanesError(f"dvc queue start failed:\n{_tail(start_log.read_text())}")
    began: dict[str, float] = {}
    done: dict[str, bool] = {}
    idle_polls = 0
    while len(done) < len(todo):
        time.sleep(poll_seconds)
        status = _queue_status(cwd)
        for p in todo:
            s = status.get(p.name)
            if p.name in done or s is None:
                continue
            if s in ("Running", "Success", "Failed") and p.name not in began:
                began[p.name] = time.monotonic()
                progress.start(p.name)
            if s in ("Success", "Failed"):
                logged = subprocess.run(_dvc("queue", "logs", p.name), cwd=cwd, env=_env(),
                                        text=True, capture_output=True).stdout
                (logs / f"{p.name}.log").parent.mkdir(parents=True, exist_ok=True)
                (logs / f"{p.name}.log").write_text(logged)
                done[p.name] = s == "Success"
                progress.finish(p.name, time.monotonic() - began[p.name], logged, done[p.name])
                if not done[p.name]:
                    progress.line(f"{p.name} failed; last lines of "
                                  f"{logs / (p.name + '.log')}:\n{_tail(logged)}")
        running = any(status.get(p.name) in ("Queued", "Running") for p in todo
                      if p.name not in done)
        idle_polls = 0 if running else idle_polls + 1
        if idle_polls >= 3 and len(done) < len(todo):
            lost = sorted(names - set(done))
            raise SSLLanesError(f"the DVC queue lost experiment(s) {', '.join(lost)}")
    return 0 if all(done.values()) else 1


def describe(specs: Iterable[TableSpec]) -> str:
    """`table list`: name, row count, one-line description."""
    specs = list(specs)
    width = max((len(s.name) for s in specs), default=0)
    return "".join(f"{s.name:<{width}}  {len(s.rows):>2} rows  {s.description}\n" for s in specs)


def read_exp_show_file(path: str | Path) -> Any:
    """A saved `dvc exp show --json` document, its shape checked (`parse_exp_show`)."""
    doc = read_json(path)
    parse_exp_show(doc, str(path))
    return doc
