"""Table records: a table rendered from its records file equals the table rendered from the
`dvc exp show --json` document the records were taken from, in every format; LaTeX carries the
CSV's numbers; bad records files are one-line errors; the code fingerprint follows the code."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from ssl_lanes import table_records as tr
from ssl_lanes import tables
from ssl_lanes.cli import main
from ssl_lanes.errors import DataError
from ssl_lanes.table_latex import escape, render_latex

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).parent / "data" / "exp_show_pretext.json"
EXTRAS = ("synth.profile=tiny", "train.steps=8", "train.batch_size=8", "train.num_workers=0",
          "evaluate.batch_size=8", "evaluate.figure_scenes=1")


def _records(doc: list) -> list[tr.TableRecord]:
    """The fixture's experiments as records, through the same planning `table run` does."""
    spec = tables.find_spec("pretext", REPO / "tables")
    exps = tables.parse_exp_show(doc)
    base = exps["pretext-baseline-terminal-s0"].params  # the defaults: no row changes them
    planned = tables.plan_table(spec, 2, EXTRAS, base, validate=False)
    seconds = {p.name: 10.0 + i for i, p in enumerate(planned)}
    return tr.from_experiments(planned, exps, "c0de", seconds)


def test_records_render_the_same_table_as_the_exp_show_document(tmp_path: Path) -> None:
    doc = json.loads(FIXTURE.read_text())
    spec = tables.find_spec("pretext", REPO / "tables")
    records = _records(doc)
    assert len(records) == 12 and {r.seed for r in records} == {0, 1}
    path = tmp_path / "pretext.json"
    tr.write_records(path, records[::-1])
    first = path.read_bytes()
    tr.write_records(path, tr.read_records(path))
    assert path.read_bytes() == first  # same records, same bytes, whatever the order
    exps = tr.as_experiments(tr.read_records(path))
    # records name the commit, not the branch it was on: the header says `41f3f1a`, not
    # `41f3f1a (master)`; otherwise every byte is the same
    unnamed = [{**entry, "name": None} for entry in doc]
    for fmt in ("md", "csv", "latex"):
        assert tables.render_table(spec, None, fmt, exps=exps) == tables.render_table(
            spec, unnamed, fmt)
    rec = next(r for r in records if r.name == "pretext-d2i-s1")
    assert rec.row == "d2i" and rec.table == "pretext" and rec.steps == 8
    assert rec.batch_size == 8 and rec.code == "c0de" and rec.overrides[0] == "train.seed=1"
    assert rec.params["pretext"] == "d2i"

    out = tmp_path / "t.tex"
    argv = ["table", "--tables", str(REPO / "tables"), "show", "pretext", "--records",
            str(path), "--format", "latex", "-o", str(out)]
    assert main(argv) == 0
    assert out.read_text() == tables.render_table(spec, unnamed, "latex")


def test_latex_carries_the_csv_numbers() -> None:
    doc = json.loads(FIXTURE.read_text())
    spec = tables.find_spec("pretext", REPO / "tables")
    res = tables.table_result(spec, doc)
    tex = render_latex(res)
    rows = list(csv.DictReader(io.StringIO(tables.render_csv(res))))
    assert tex.count("\\toprule") == tex.count("\\midrule") == tex.count("\\bottomrule") == 1
    body = tex.split("\\midrule\n")[1].split("\\bottomrule")[0].strip().splitlines()
    assert len(body) == len(rows)
    for line, row in zip(body, rows, strict=True):
        cells = [c.strip() for c in line.rstrip("\\").split(" & ")]
        assert cells[0].startswith(escape(row["label"]))
        assert len(cells) == 2 + 3 * len(spec.metrics)
        for i, m in enumerate(spec.metrics):
            col = f"{m}_pct" if m in spec.percent else m
            digits = 2 if m in spec.percent else 3
            mean = cells[2 + 3 * i].replace("$-$", "-").split(" $\\pm$ ")[0]
            assert mean == f"{float(row[f'{col}_mean']):.{digits}f}"
            if row[f"{col}_delta"]:
                d = re.match(r"(\S+) \[(\S+), (\S+)\]",
                             cells[4 + 3 * i].replace("$-$", "-").replace("$+$", "+"))
                assert d is not None
                assert [float(x) for x in d.groups()] == pytest.approx(
                    [float(row[f"{col}_delta{s}"]) for s in ("", "_lo", "_hi")],
                    abs=0.6 * 10 ** -digits)
    assert escape("25 % of_train & {x}") == r"25 \% of\_train \& \{x\}"


@pytest.mark.parametrize("text,problem", [
    ("[]", "not a ssl-lanes-table-records file"),
    ('{"format": "ssl-lanes-table-records", "version": 9, "records": []}', "version 9"),
    ('{"format": "ssl-lanes-table-records", "version": 1, "records": {}}', "must be a list"),
    ('{"format": "ssl-lanes-table-records", "version": 1, "records": [{"name": 1}]}',
     "exactly the keys"),
    ("\xff\xfe", "not a readable JSON"),
])
def test_bad_records_files_are_one_line_errors(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "r.json"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(DataError) as err:
        tr.read_records(path)
    assert problem in str(err.value) and str(path) in str(err.value)
    assert "\n" not in str(err.value)


def test_a_record_twice_and_wrong_types_are_refused(tmp_path: Path) -> None:
    rec = _records(json.loads(FIXTURE.read_text()))[0]
    path = tmp_path / "r.json"
    tr.write_records(path, [rec])
    doc = json.loads(path.read_text())
    doc["records"].append(doc["records"][0])
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError, match="recorded twice"):
        tr.read_records(path)
    doc["records"] = [dict(doc["records"][0], seed="0")]
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError, match="seed must be int"):
        tr.read_records(path)


def test_code_fingerprint_follows_stage_code_only(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    shutil.copytree(REPO, repo, ignore=shutil.ignore_patterns(
        ".git", "data", "results", ".dvc", "__pycache__", "*.egg-info"))

    def git(*args: str) -> None:
        subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True)

    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "a")
    first = tr.code_fingerprint(repo)
    (repo / "docs" / "method.md").write_text("changed\n")
    (repo / "tests" / "test_x.py").write_text("x = 1\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "b")
    assert tr.code_fingerprint(repo) == first  # docs and tests are not stage code
    with open(repo / "train" / "losses.py", "a") as f:
        f.write("# changed\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    assert tr.code_fingerprint(repo) != first
    assert "train/losses.py" in tr.code_paths(repo / "dvc.yaml")
