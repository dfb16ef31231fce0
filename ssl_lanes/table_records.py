"""A table's records: one entry per finished experiment, enough to re-render the table anywhere.

`ssl-lanes table run NAME` appends a record per experiment it finishes (or finds up to date) to
the table's records file; `ssl-lanes table show NAME --records FILE` renders Markdown, CSV, PNG
or LaTeX from that file alone, with no DVC experiment present. A record holds:

- `name` (`<table>-<row>-s<seed>`), `row`, `seed`;
- `overrides`: the `-S` overrides the experiment ran with, in order;
- `params`: the experiment's whole params.yaml after them (what `dvc exp show` reports);
- `revision`: the git commit it ran on; `code`: the fingerprint of the code the pipeline's
  stages depend on (`code_fingerprint`): two revisions that differ only in docs, tests or
  benchmarks have the same code fingerprint;
- `steps`, `batch_size`: the schedule; `metrics`: the evaluate stage's metrics.json (numbers
  only); `seconds`: wall time of the experiment's `dvc exp run` (None when not measured).

`table run` skips a row × seed whose record has the same params and code fingerprint, so a table
can be built over several runs or machines, and a failure loses only its own row × seed. The file
is JSON with sorted keys and records sorted by name: the same records give the same bytes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError, DataError
from .files import atomic_write_json
from .user_files import read_versioned_json

RECORDS_FORMAT = "ssl-lanes-table-records"
RECORDS_VERSION = 1


@dataclass(frozen=True)
class TableRecord:
    name: str
    table: str
    row: str
    seed: int
    overrides: tuple[str, ...]
    params: dict
    revision: str
    code: str
    steps: int | None
    batch_size: int | None
    metrics: dict[str, float]
    seconds: float | None

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["overrides"] = list(self.overrides)
        return out


_FIELDS = {f.name: f for f in dataclasses.fields(TableRecord)}
_TYPES: dict[str, tuple[type, ...]] = {
    "name": (str,), "table": (str,), "row": (str,), "seed": (int,), "overrides": (list,),
    "params": (dict,), "revision": (str,), "code": (str,), "steps": (int, type(None)),
    "batch_size": (int, type(None)), "metrics": (dict,), "seconds": (float, int, type(None))}


def _record(raw: Any, where: str) -> TableRecord:
    if not isinstance(raw, dict) or set(raw) != set(_FIELDS):
        raise ConfigError(f"{where}: a record must have exactly the keys {sorted(_FIELDS)}")
    for key, types in _TYPES.items():
        value = raw[key]
        if isinstance(value, bool) or not isinstance(value, types):
            raise ConfigError(f"{where}: {key} must be {' or '.join(t.__name__ for t in types)}, "
                              f"got {type(value).__name__}")
    if not all(isinstance(x, str) for x in raw["overrides"]):
        raise ConfigError(f"{where}: overrides must be strings")
    metrics = raw["metrics"]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in metrics.values()):
        raise ConfigError(f"{where}: metrics must be numbers")
    return TableRecord(**{**raw, "overrides": tuple(raw["overrides"]),
                          "metrics": {k: float(v) for k, v in metrics.items()},
                          "seconds": None if raw["seconds"] is None else float(raw["seconds"])})


def read_records(path: str | Path) -> list[TableRecord]:
    """The records of a file (none when it does not exist); one-line `DataError` otherwise."""
    path = Path(path)
    if not path.exists():
        return []
    doc = read_versioned_json(path, RECORDS_FORMAT, RECORDS_VERSION)
    records = doc.get("records")
    if not isinstance(records, list):
        raise DataError(path, "records must be a list")
    try:
        out = [_record(r, f"records[{i}]") for i, r in enumerate(records)]
    except ConfigError as exc:
        raise DataError(path, str(exc)) from None
    names = [r.name for r in out]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[0]
        raise DataError(path, f"experiment {dup} is recorded twice")
    return out


def write_records(path: str | Path, records: Iterable[TableRecord]) -> None:
    ordered = sorted(records, key=lambda r: r.name)
    atomic_write_json(path, {"format": RECORDS_FORMAT, "version": RECORDS_VERSION,
                             "records": [r.to_json() for r in ordered]})


def merge(old: Sequence[TableRecord], new: Iterable[TableRecord]) -> list[TableRecord]:
    """`old` with each of `new` replacing the record of the same name (or added)."""
    by_name = {r.name: r for r in old}
    by_name.update({r.name: r for r in new})
    return list(by_name.values())


def code_paths(dvc_yaml: str | Path = "dvc.yaml") -> list[str]:
    """Every dependency path of every stage in dvc.yaml without `${...}` interpolation (the
    code files and folders; data deps are interpolated paths), plus dvc.yaml itself."""
    path = Path(dvc_yaml)
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise DataError(path, f"not a readable dvc.yaml ({type(exc).__name__})") from None
    paths = {path.name}
    for stage in (doc or {}).get("stages", {}).values():
        body = stage.get("do", stage) if isinstance(stage, dict) else {}
        for dep in body.get("deps") or []:
            if isinstance(dep, str) and "${" not in dep:
                paths.add(dep)
    return sorted(paths)


def code_fingerprint(cwd: str | Path = ".") -> str:
    """16 hex digits over the git blob ids of every committed file under the stages' code
    dependencies (`code_paths`): what the experiments of a commit computed with."""
    cwd = Path(cwd)
    paths = code_paths(cwd / "dvc.yaml")
    res = subprocess.run(["git", "ls-files", "-s", "--", *paths], cwd=cwd, text=True,
                         capture_output=True)
    if res.returncode != 0:
        raise ConfigError(f"{cwd}: git ls-files failed ({res.stderr.strip()[:120]})")
    h = hashlib.sha256()
    for line in sorted(res.stdout.splitlines()):
        meta, _, name = line.partition("\t")
        h.update(f"{meta.split()[1]} {name}\n".encode())
    return h.hexdigest()[:16]


def as_experiments(records: Iterable[TableRecord]) -> dict:
    """The records as `tables.ExpRecord`s by name (what `table_result` reads), each done on its
    own revision."""
    from .tables import ExpRecord

    return {r.name: ExpRecord(name=r.name, rev=r.revision, baseline=r.revision,
                              baseline_name="", params=r.params, metrics=dict(r.metrics),
                              state="done") for r in records}


def from_experiments(planned: Iterable[Any], exps: dict, code: str,
                     seconds: dict[str, float]) -> list[TableRecord]:
    """Records of the planned experiments (`tables.Planned`) that finished with their planned
    params, from `dvc exp show` (`tables.parse_exp_show`)."""
    out = []
    for p in planned:
        e = exps.get(p.name)
        if e is None or e.metrics is None or e.params != p.params:
            continue
        steps, batch = schedule_of(e.params)
        table = p.name[:-len(f"-{p.row.name}-s{p.seed}")]
        out.append(TableRecord(name=p.name, table=table, row=p.row.name, seed=p.seed,
                               overrides=tuple(p.overrides), params=e.params,
                               revision=e.baseline, code=code, steps=steps, batch_size=batch,
                               metrics=dict(sorted(e.metrics.items())),
                               seconds=round(seconds[p.name], 1) if p.name in seconds
                               else None))
    return out


def schedule_of(params: dict) -> tuple[int | None, int | None]:
    """(steps, batch_size) of an experiment's params (steps None when trained by epochs)."""
    train = params.get("train") or {}
    steps = train.get("steps") if not (train.get("epochs") or 0) > 0 else None
    return (steps if isinstance(steps, int) else None,
            train.get("batch_size") if isinstance(train.get("batch_size"), int) else None)


__all__ = ["TableRecord", "as_experiments", "code_fingerprint", "code_paths",
           "from_experiments", "merge", "read_records", "schedule_of", "write_records"]
