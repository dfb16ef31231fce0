"""The table machinery: spec files, params overrides as DVC applies them, the paired Δ, rendering
from a `dvc exp show --json` document, and (slow) a whole table run as DVC experiments.

`tests/data/exp_show_pretext.json` is the `dvc exp show --json` output of a real
`ssl-lanes table run pretext --seeds 2 -S synth.profile=tiny -S train.steps=8 -S
train.batch_size=8 -S train.num_workers=0 -S evaluate.batch_size=8 -S evaluate.figure_scenes=1`
(plus one unrelated experiment, `timing`), with each experiment's `deps`, `outs` and
non-evaluate metrics removed to keep it small.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from scipy import stats

from ssl_lanes import tables
from ssl_lanes.cli import main
from ssl_lanes.errors import ConfigError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the backport (a test extra)
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
FIXTURE = Path(__file__).parent / "data" / "exp_show_pretext.json"
FIXTURE_EXTRAS = ("synth.profile=tiny", "train.steps=8", "train.batch_size=8",
                  "train.num_workers=0", "evaluate.batch_size=8", "evaluate.figure_scenes=1")
SPECS = tables.list_specs(REPO / "tables")
DATA_STAGES = {"synth", "preprocess@train", "preprocess@val", "preprocess@test"}


def fixture_doc() -> list:
    return json.loads(FIXTURE.read_text())


def fixture_metrics(doc: list) -> dict[str, dict[str, float]]:
    """Experiment name → evaluate metrics, read straight from the document (no tables code)."""
    out = {}
    for entry in doc:
        for exp in entry.get("experiments") or []:
            rev = exp["revs"][0]
            out[rev["name"]] = rev["data"]["metrics"]["results/evaluate/metrics.json"]["data"]
    return out


def read_csv(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


# ---------------------------------------------------------------------------------------------
# Specs


def test_every_table_the_paper_has_is_specified() -> None:
    """The paper's four tables plus ours: combined tasks and the pretext-choice (`fixes`) rows."""
    counts = {s.name: len(s.rows) for s in SPECS}
    assert counts == {"pretext": 6, "masking": 4, "d2i": 2, "analysis": 27, "combined": 5,
                      "fixes": 5}


@pytest.mark.parametrize("spec,row", [(s, r) for s in SPECS for r in s.rows],
                         ids=[f"{s.name}-{r.name}" for s in SPECS for r in s.rows])
def test_row_overrides_are_valid_params(spec: tables.TableSpec, row: tables.Row) -> None:
    """Every override names an existing key, parses, and passes the typed params' checks."""
    base = tables.read_params_file(REPO / "params.yaml")
    applied = tables.apply_overrides(base, ["train.seed=1", *row.overrides], str(spec.path))
    def at(key: str) -> object:
        node = applied
        for part in key.split("."):
            node = node[part]
        return node

    for text in row.overrides:
        key, _, value = text.partition("=")
        ref = re.fullmatch(r"\$\{([\w.]+)\}", value)  # an interpolation: the other key's value
        assert at(key) == (at(ref.group(1)) if ref else yaml.safe_load(value)), text
    assert applied["train"]["seed"] == 1


def test_paper_numbers_are_stored_as_printed() -> None:
    """MR as the paper prints it (percent), distances in metres; the paper's baseline is the
    one without the terminal loss, and the Δ reference of the pretext table is ours with it."""
    for spec in SPECS:
        for row in spec.rows:
            for metric, value in row.paper.items():
                if metric in spec.percent:
                    assert 1.0 < value < 100.0, (spec.name, row.name, metric)
                else:
                    assert 0.0 < value < 5.0, (spec.name, row.name, metric)
    pretext = tables.find_spec("pretext", REPO / "tables")
    base = pretext.row("baseline")
    assert base.overrides == ("loss.terminal_weight=0",)
    assert base.paper == {"minADE_1": 1.42, "minFDE_1": 3.18, "MR_1": 51.35, "minADE_6": 0.73,
                          "minFDE_6": 1.12, "MR_6": 11.07}
    assert pretext.reference == "baseline-terminal"
    assert pretext.row("baseline-terminal").overrides == ("loss.terminal_weight=1",)
    assert not pretext.row("baseline-terminal").paper
    analysis = tables.find_spec("analysis", REPO / "tables")
    for row in analysis.rows:  # each "ours" row against its own setting's baseline
        if row.name.endswith("-ours"):
            assert analysis.reference_of(row) == row.name.replace("-ours", "-baseline")


def _write_spec(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "t.yaml"
    path.write_text(text)
    return path


GOOD = """title: T
description: d
metrics: [minFDE_6, MR_6]
percent: [MR_6]
reference: a
rows:
  - {name: a, set: [pretext=mask]}
  - {name: b, set: [pretext=d2i], paper: {MR_6: 9.1}}
"""


@pytest.mark.parametrize("edit,message", [
    (("title: T", "title: T\ncolour: red"), "unknown key(s) colour"),
    (("reference: a", "reference: z"), "reference 'z' is not a row"),
    (("reference: a\n", ""), "name a reference row"),
    (("[pretext=d2i]", "[pretext]"), "'pretext' is not a key=value override"),
    (("[pretext=d2i]", "[train.seed=3]"), "sets train.seed"),
    (("name: b", "name: a"), "row names must be distinct"),
    (("{MR_6: 9.1}", "{MR_1: 9.1}"), "paper must map table metrics"),
    (("name: b", "name: B_b"), "name must be lower-case"),
    (("percent: [MR_6]", "percent: [MR_1]"), "include every percent metric"),
    (("rows:", "rows: [\n"), "not valid YAML"),
])
def test_bad_spec_is_one_error_naming_the_file(tmp_path: Path, edit: tuple[str, str],
                                               message: str) -> None:
    assert tables.load_spec(_write_spec(tmp_path, GOOD)).rows[1].paper == {"MR_6": 9.1}
    path = _write_spec(tmp_path, GOOD.replace(*edit, 1))
    with pytest.raises(ConfigError) as err:
        tables.load_spec(path)
    assert str(err.value).startswith(str(path)) and message in str(err.value)
    assert "\n" not in str(err.value)


def test_override_of_a_missing_key_or_bad_value_is_named() -> None:
    base = tables.read_params_file(REPO / "params.yaml")
    with pytest.raises(ConfigError, match=r"row x: -S train\.nosuch=1: params\.yaml has no key"):
        tables.apply_overrides(base, ["train.nosuch=1"], "row x")
    with pytest.raises(ConfigError, match=r"row x: .*mask"):
        tables.apply_overrides(base, ["mask.mode=sideways"], "row x")
    with pytest.raises(ConfigError, match=r"row x: -S pretext=\[mask: "):
        tables.apply_overrides(base, ["pretext=[mask"], "row x")


def test_extra_override_may_not_redefine_a_row(tmp_path: Path) -> None:
    spec = tables.load_spec(_write_spec(tmp_path, GOOD))
    base = tables.read_params_file(REPO / "params.yaml")
    with pytest.raises(ConfigError, match="row a sets pretext itself"):
        tables.plan_table(spec, 1, ["pretext=success"], base)
    with pytest.raises(ConfigError, match="use --seeds"):
        tables.plan_table(spec, 1, ["train.seed=4"], base)
    planned = tables.plan_table(spec, 2, ["train.steps=5"], base)
    assert [p.name for p in planned] == ["t-a-s0", "t-b-s0", "t-a-s1", "t-b-s1"]
    assert planned[3].overrides == ("train.seed=1", "pretext=d2i", "train.steps=5")
    assert planned[3].params["train"]["steps"] == 5 and planned[3].params["pretext"] == "d2i"
    # An interpolation in a row resolves after every override, extras included.
    analysis = tables.find_spec("analysis", REPO / "tables")
    ours = tables.plan_table(analysis, 1, ["train.steps=7"], base)[1]
    assert ours.name == "analysis-full-ours-s0" and ours.params["pretrain"]["steps"] == 7


def test_table_list_and_errors_through_the_cli(capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)
    assert main(["table", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(SPECS)
    assert any(re.fullmatch(r"pretext\s+6 rows\s+.*Table 2\)", line) for line in lines), lines
    assert main(["table", "show", "nosuch"]) == 2
    err = capsys.readouterr()
    assert err.out == "" and err.err.count("\n") == 1 and "tables/nosuch.yaml" in err.err


# ---------------------------------------------------------------------------------------------
# Statistics


def test_paired_delta_against_a_hand_computation() -> None:
    row = {0: 1.0, 1: 1.5, 2: 0.9}
    ref = {0: 1.2, 1: 1.4, 2: 1.3, 3: 9.9}  # seed 3 has no partner: not used
    d = tables.paired_delta(row, ref)
    assert d is not None and d.n == 3
    # differences −0.2, +0.1, −0.4: mean −1/6, sample sd √(0.38/6), t(0.975, 2) = 4.302652729...
    mean, sd = -1 / 6, math.sqrt(0.38 / 6)
    half = 4.302652729749464 * sd / math.sqrt(3)
    assert d.mean == pytest.approx(mean, rel=1e-12)
    assert d.lo == pytest.approx(mean - half, rel=1e-9)
    assert d.hi == pytest.approx(mean + half, rel=1e-9)
    assert (d.lo, d.hi) == pytest.approx((-0.7918276, 0.4584943), abs=1e-7)
    ci = stats.ttest_rel([1.0, 1.5, 0.9], [1.2, 1.4, 1.3]).confidence_interval(0.95)
    assert (d.lo, d.hi) == pytest.approx((ci.low, ci.high), rel=1e-9)
    one = tables.paired_delta({0: 2.0}, {0: 1.5, 1: 3.0})
    assert one == tables.Delta(1, 0.5, None, None)
    assert tables.paired_delta({1: 2.0}, {0: 1.0}) is None


# ---------------------------------------------------------------------------------------------
# Rendering from a captured `dvc exp show --json`


def test_csv_numbers_equal_the_json() -> None:
    doc = fixture_doc()
    spec = tables.find_spec("pretext", REPO / "tables")
    metrics = fixture_metrics(doc)
    rows = read_csv(tables.render_table(spec, doc, "csv"))
    assert [r["row"] for r in rows] == [r.name for r in spec.rows]
    for line in rows:
        row = spec.row(line["row"])
        assert line["seeds"] == "2" and line["missing_seeds"] == ""
        for m in spec.metrics:
            scale = 100.0 if m.startswith("MR_") else 1.0
            vals = [scale * metrics[f"pretext-{row.name}-s{s}"][m] for s in (0, 1)]
            col = f"{m}_pct" if m.startswith("MR_") else m
            assert float(line[f"{col}_mean"]) == pytest.approx(statistics.fmean(vals), rel=1e-12)
            assert float(line[f"{col}_std"]) == pytest.approx(statistics.stdev(vals), rel=1e-9,
                                                              abs=1e-12)
            assert line[f"{col}_paper"] == ("" if m not in row.paper else repr(row.paper[m]))
            if row.name == "baseline-terminal":
                assert line["reference"] == "" and line[f"{col}_delta"] == ""
                continue
            refs = [scale * metrics[f"pretext-baseline-terminal-s{s}"][m] for s in (0, 1)]
            diffs = [a - b for a, b in zip(vals, refs, strict=True)]
            assert float(line[f"{col}_delta"]) == pytest.approx(statistics.fmean(diffs),
                                                                rel=1e-9, abs=1e-12)
            half = stats.t.ppf(0.975, 1) * statistics.stdev(diffs) / math.sqrt(2)
            assert float(line[f"{col}_delta_hi"]) == pytest.approx(
                statistics.fmean(diffs) + half, rel=1e-9, abs=1e-9)


def test_markdown_header_cells_and_determinism() -> None:
    doc = fixture_doc()
    spec = tables.find_spec("pretext", REPO / "tables")
    text = tables.render_table(spec, doc, "md")
    assert text == tables.render_table(spec, fixture_doc(), "md")
    assert "- Dataset: synthetic (profile tiny, seed 0, train/val/test sequences " \
           "preset/preset/preset)" in text
    assert "- Training steps: 8; batch: 8" in text
    assert f"- Git revision: {doc[1]['rev'][:7]} (master)" in text
    assert "- Seeds: 2 (train.seed 0, 1)" in text
    m = fixture_metrics(doc)
    a, b = m["pretext-mask-s0"]["minFDE_6"], m["pretext-mask-s1"]["minFDE_6"]
    cell = f"{(a + b) / 2:.3f} ± {statistics.stdev([a, b]):.3f} | 1.02 |"
    line = next(x for x in text.splitlines() if x.startswith("| Lane masking |"))
    assert cell in line and line.startswith("| Lane masking | 2/2 |")
    assert "| Baseline with terminal loss (our default) (reference) | 2/2 |" in text
    mr = 100 * (m["pretext-baseline-s0"]["MR_6"] + m["pretext-baseline-s1"]["MR_6"]) / 2
    assert f"| {mr:.2f} ± " in next(x for x in text.splitlines() if "the paper's baseline" in x)


def _drop(doc: list, name: str) -> list:
    doc = copy.deepcopy(doc)
    doc[1]["experiments"] = [x for x in doc[1]["experiments"] if x["revs"][0]["name"] != name]
    return doc


def test_missing_and_stale_seeds_are_reported() -> None:
    spec = tables.find_spec("pretext", REPO / "tables")
    doc = _drop(fixture_doc(), "pretext-mask-s1")
    rows = {r["row"]: r for r in read_csv(tables.render_table(spec, doc, "csv"))}
    assert rows["mask"]["seeds"] == "1" and rows["mask"]["missing_seeds"] == "1"
    assert rows["mask"]["minFDE_6_delta"] != "" and rows["mask"]["minFDE_6_delta_lo"] == ""
    assert rows["d2i"]["missing_seeds"] == ""
    md = tables.render_table(spec, doc, "md")
    assert "| Lane masking | 1/2 (missing s1) |" in md
    # An experiment whose params no longer carry its row's overrides is left out, and said so.
    doc = fixture_doc()
    for x in doc[1]["experiments"]:
        if x["revs"][0]["name"] == "pretext-d2i-s0":
            x["revs"][0]["data"]["params"]["params.yaml"]["data"]["pretext"] = "mask"
    md = tables.render_table(spec, doc, "md")
    assert "| Distance to intersection | 1/2 (missing s0) |" in md
    assert "- Distance to intersection: experiment(s) for seed(s) 0 have params that differ" in md
    with pytest.raises(ConfigError, match="no finished experiment of table d2i"):
        tables.render_table(tables.find_spec("d2i", REPO / "tables"), fixture_doc(), "md")


def test_runs_already_present_with_the_same_params_are_not_rerun() -> None:
    doc = fixture_doc()
    spec = tables.find_spec("pretext", REPO / "tables")
    head = doc[1]["rev"]
    base = doc[1]["data"]["params"]["params.yaml"]["data"]  # the baseline commit's params.yaml
    existing = tables.parse_exp_show(doc)
    assert "timing" in existing and existing["pretext-mask-s1"].baseline == head
    same = tables.plan_table(spec, 2, FIXTURE_EXTRAS, base, validate=False)
    assert tables.pending(same, existing, head) == ([], [])
    more = tables.plan_table(spec, 3, FIXTURE_EXTRAS, base, validate=False)
    todo, replace = tables.pending(more, existing, head)
    assert [p.name for p in todo] == [f"pretext-{r.name}-s2" for r in spec.rows] and not replace
    other = tables.plan_table(spec, 2, [*FIXTURE_EXTRAS[:1], "train.steps=9",
                                        *FIXTURE_EXTRAS[2:]], base, validate=False)
    todo, replace = tables.pending(other, existing, head)
    assert len(todo) == 12 and sorted(replace) == sorted(p.name for p in other)
    todo, replace = tables.pending(same, existing, "0" * 40)  # another commit's experiments
    assert len(todo) == 12 and not replace


def test_stage_lines_of_dvc_output() -> None:
    log = ("Stage 'synth' is cached - skipping run, checking out outputs\n"
           "Stage 'preprocess@val' didn't change, skipping\n"
           "Running stage 'train':\n> ssl-lanes train\nRunning stage 'evaluate':\n")
    assert tables.stages_in_log(log) == (["train", "evaluate"], ["synth", "preprocess@val"])


# ---------------------------------------------------------------------------------------------
# End to end: a table run as DVC experiments in a temporary copy of the project


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.update(GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@example.invalid", GIT_COMMITTER_NAME="t",
               GIT_COMMITTER_EMAIL="t@example.invalid", DVC_NO_ANALYTICS="1")
    return env


def _run(cwd: Path, *cmd: str, timeout: float = 1800) -> str:
    res = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True,
                         timeout=timeout)
    assert res.returncode == 0, f"{' '.join(cmd)} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


#: Every row of a table run on the tiny synthetic profile with a short schedule.
E2E_EXTRAS = ("synth.profile=tiny", "train.steps=8", "train.batch_size=2", "train.num_workers=0",
              "evaluate.batch_size=10", "evaluate.figure_scenes=1")


def _progress(out: str) -> list[tuple[str, list[str], list[str]]]:
    """(experiment, stages run, stages from cache) of each `finished` line of a table run."""
    lines = re.findall(r"finished \d+/\d+ (\S+) in \S+ \(ran: ([^;]*); from cache: ([^)]*)\)",
                       out)
    return [(n, [s for s in ran.split(", ") if s != "-"],
             [s for s in cached.split(", ") if s != "-"]) for n, ran, cached in lines]


def _make_project(path: Path, extra_specs: dict[str, str] | None = None) -> Path:
    """A git + DVC copy of the project at `path` (its params.yaml as is, plus `extra_specs`:
    table name → spec text), committed."""
    if shutil.which("git") is None:
        pytest.skip("git is needed for DVC")
    path.mkdir(parents=True)
    for name in ("dvc.yaml", "params.yaml", ".dvcignore", "pyproject.toml"):
        shutil.copy(REPO / name, path / name)
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    for code in sorted(set(pyproject["tool"]["setuptools"]["package-dir"].values())) + ["tables"]:
        shutil.copytree(REPO / code, path / code,
                        ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name, text in (extra_specs or {}).items():
        (path / "tables" / f"{name}.yaml").write_text(text)
    _run(path, "git", "init", "-q")
    _run(path, "dvc", "init", "-q")
    _run(path, "dvc", "config", "core.analytics", "false")
    _run(path, "git", "add", "-A")
    _run(path, "git", "commit", "-qm", "project")
    return path


@pytest.fixture(scope="module")
def table_project(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, float]:
    """A git + DVC copy of the project (its params.yaml as is) after
    `ssl-lanes table run pretext --seeds 2 -S <E2E_EXTRAS>`: (path, stdout, seconds)."""
    path = _make_project(tmp_path_factory.mktemp("tables") / "project")
    t = time.monotonic()
    out = _run(path, "ssl-lanes", "table", "run", "pretext", "--seeds", "2",
               *[a for x in E2E_EXTRAS for a in ("-S", x)])
    return path, out, time.monotonic() - t


@pytest.mark.slow
def test_table_run_then_show_equals_dvc_exp_show(table_project: tuple[Path, str, float]) -> None:
    path, out, seconds = table_project
    print(f"table run pretext, 12 experiments: {seconds:.0f} s")
    done = _progress(out)
    assert len(done) == 12 and len({n for n, _, _ in done}) == 12, out
    # Only the first experiment computes the data; every other restores it from the run-cache.
    first, *rest = done
    assert DATA_STAGES <= set(first[1]), out
    for name, ran, cached in rest:
        assert not DATA_STAGES & set(ran) and DATA_STAGES <= set(cached), (name, out)
        assert {"train", "evaluate"} <= set(ran), (name, out)
    # The workspace is untouched (experiments run in temporary copies).
    assert _run(path, "git", "status", "--porcelain", "--untracked-files=no") == ""
    doc = json.loads(_run(path, sys.executable, "-m", "dvc", "exp", "show", "--json"))
    metrics = fixture_metrics([e for e in doc if e.get("rev") != "workspace"])
    rows = read_csv(_run(path, "ssl-lanes", "table", "show", "pretext", "--format", "csv"))
    spec = tables.find_spec("pretext", path / "tables")
    assert len(rows) == 6 and [r["row"] for r in rows] == [r.name for r in spec.rows]
    for line in rows:
        assert line["seeds"] == "2" and line["missing_seeds"] == ""
        for m in spec.metrics:
            scale, col = (100.0, f"{m}_pct") if m.startswith("MR_") else (1.0, m)
            vals = [scale * metrics[f"pretext-{line['row']}-s{s}"][m] for s in (0, 1)]
            assert float(line[f"{col}_mean"]) == pytest.approx(statistics.fmean(vals), rel=1e-12)
            assert float(line[f"{col}_std"]) == pytest.approx(statistics.stdev(vals), rel=1e-9,
                                                              abs=1e-12)
        paper = spec.row(line["row"]).paper
        assert [line[f"{'MR_6_pct' if m == 'MR_6' else m}_paper"] != "" for m in
                ("minADE_6", "minFDE_6", "MR_6")] == [bool(paper)] * 3
    md = _run(path, "ssl-lanes", "table", "show", "pretext")
    assert "- Dataset: synthetic (profile tiny" in md and "batch: 2" in md
    # A second run finds every experiment up to date and runs nothing.
    again = _run(path, "ssl-lanes", "table", "run", "pretext", "--seeds", "2",
                 *[a for x in E2E_EXTRAS for a in ("-S", x)])
    assert "12 up to date, 0 to run" in again and "started" not in again


@pytest.mark.slow
def test_maneuver_labels_come_from_the_run_cache(table_project: tuple[Path, str, float]) -> None:
    _, out, _ = table_project
    for name, ran, cached in _progress(out)[1:]:
        assert "maneuvers" in cached and "maneuvers" not in ran, name


@pytest.mark.slow
def test_parallel_run_through_the_dvc_queue(table_project: tuple[Path, str, float]) -> None:
    path, _, _ = table_project
    out = _run(path, "ssl-lanes", "table", "run", "d2i", "--seeds", "1", "--jobs", "2",
               *[a for x in E2E_EXTRAS for a in ("-S", x)])
    done = dict((n, (ran, cached)) for n, ran, cached in _progress(out))
    assert sorted(done) == ["d2i-classification-s0", "d2i-regression-s0"], out
    for ran, cached in done.values():  # the data of the pretext run, from the run-cache
        assert DATA_STAGES <= set(cached) and not DATA_STAGES & set(ran), out
    assert {"train", "evaluate"} <= set(done["d2i-classification-s0"][0]), out
    # d2i regression is the default d2i loss: the same params as pretext-d2i-s0, whose train and
    # evaluate outputs the run-cache restores instead of training again.
    assert {"train", "evaluate"} <= set(done["d2i-regression-s0"][1]), out
    rows = read_csv(_run(path, "ssl-lanes", "table", "show", "d2i", "--format", "csv"))
    assert [(r["row"], r["seeds"]) for r in rows] == [("classification", "1"),
                                                      ("regression", "1")]
    doc = json.loads(_run(path, sys.executable, "-m", "dvc", "exp", "show", "--json"))
    metrics = fixture_metrics([e for e in doc if e.get("rev") != "workspace"])
    assert metrics["d2i-regression-s0"] == metrics["pretext-d2i-s0"]


# ---------------------------------------------------------------------------------------------
# A killed table run, run again


#: Two rows, one seed: the smallest table with a second experiment.
KILL_SPEC = """title: K
description: two rows for the kill tests
metrics: [minADE_6, minFDE_6, MR_6]
reference: a
rows:
  - {name: a, set: [loss.terminal_weight=1]}
  - {name: b, set: [loss.terminal_weight=0]}
"""
KILL_RUN = ("ssl-lanes", "table", "run", "k", "--seeds", "1",
            *[a for x in E2E_EXTRAS for a in ("-S", x)])


def _metrics(path: Path) -> dict[str, dict[str, float]]:
    doc = json.loads(_run(path, sys.executable, "-m", "dvc", "exp", "show", "--json"))
    return fixture_metrics([e for e in doc if e.get("rev") != "workspace"])


def _start(path: Path) -> subprocess.Popen:
    """`ssl-lanes table run k` in a process group of its own (as a shell runs a command)."""
    return subprocess.Popen(KILL_RUN, cwd=path, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _wait_for(path: Path, exp: str, pattern: str, proc: subprocess.Popen,
              timeout: float = 1800) -> None:
    """Until the DVC output of experiment `exp` shows `pattern` (a stage has started)."""
    log = path / tables.LOG_DIR / f"{exp}.log"
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        if log.is_file() and re.search(pattern, log.read_text(errors="replace"), re.M):
            return
        assert proc.poll() is None, f"table run ended before {exp}: {pattern}:\n" + (
            proc.stdout.read() if proc.stdout else "")
        time.sleep(0.2)
    raise AssertionError(f"{exp} never showed {pattern!r}")


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the table run's whole process group, and wait until every member is gone."""
    os.killpg(proc.pid, 9)
    proc.wait(timeout=60)
    t = time.monotonic()
    while time.monotonic() - t < 60:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.2)
    raise AssertionError("processes of the killed table run are still alive")


def _temp_workspaces(path: Path) -> list[Path]:
    """DVC's temp experiment workspaces (`dvc exp run --temp`) present in the project."""
    root = path / tables.EXPS_TMP / "standalone"
    return sorted(p for p in root.iterdir() if p.name != "run") if root.is_dir() else []


@pytest.mark.slow
def test_killed_table_run_is_run_again(tmp_path: Path) -> None:
    """`table run` killed in preprocess, in train (its `dvc exp run` only) and in the second
    experiment's evaluate: each rerun removes the dead run DVC still lists as running and goes
    on, and the table ends with the metrics of a run never interrupted. A run with a live
    process is refused, and the command the message names stops it."""
    ref = _make_project(tmp_path / "reference", {"k": KILL_SPEC})
    path = _make_project(tmp_path / "killed", {"k": KILL_SPEC})
    _run(ref, *KILL_RUN)
    expected = _metrics(ref)
    assert sorted(expected) == ["k-a-s0", "k-b-s0"]

    # 1. kill -9 of the process group while the first experiment preprocesses.
    proc = _start(path)
    _wait_for(path, "k-a-s0", r"^Running stage 'preprocess@", proc)
    _kill_group(proc)
    doc = json.loads(_run(path, sys.executable, "-m", "dvc", "exp", "show", "--json"))
    assert tables.parse_exp_show(doc)["k-a-s0"].state == "running"  # what DVC still believes
    [workspace] = _temp_workspaces(path)

    # 2. A process still working in the experiment's workspace (a stage that outlived its
    # `dvc exp run`) makes it a running experiment: refused, with a command that stops it.
    stray = subprocess.Popen(["sleep", "600"], cwd=workspace)
    res = subprocess.run(KILL_RUN, cwd=path, env=_env(), capture_output=True, text=True)
    assert res.returncode == 2 and res.stdout == "", res
    [line] = res.stderr.splitlines()
    assert line == (f"ssl-lanes table: error: experiment k-a-s0 is running (pid {stray.pid}); "
                    f"wait for it or stop it with `kill {stray.pid}`")
    command = re.search(r"`([^`]+)`$", line).group(1)
    subprocess.run(command, shell=True, check=True)
    assert stray.wait(timeout=30) == -15
    assert workspace.is_dir()  # nothing was removed while it ran

    # 3. Rerun: recovered; then its `dvc exp run` alone is killed (with what it runs) in train.
    proc = _start(path)
    _wait_for(path, "k-a-s0", r"^Running stage 'train'", proc)
    import psutil  # a DVC dependency

    child = psutil.Process(int((path / tables.LOG_DIR / "k-a-s0.pid").read_text()))
    victims = [child, *child.children(recursive=True)]
    for victim in victims:
        victim.kill()
    psutil.wait_procs(victims, timeout=60)
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 1, out
    assert re.search(r"^\[[\d:]+\] recovered k-a-s0: its dvc exp run is dead", out, re.M), out
    assert "k-a-s0 failed (killed by signal 9)" in out, out
    assert not workspace.exists()

    # 4. Rerun: recovered again; the first experiment finishes, the second is killed (the whole
    # process group) in evaluate.
    proc = _start(path)
    _wait_for(path, "k-b-s0", r"^Running stage 'evaluate'", proc)
    _kill_group(proc)
    assert "finished 1/2 k-a-s0" in proc.stdout.read()

    # 5. The last rerun recovers k-b-s0, keeps k-a-s0 and completes the table.
    out = _run(path, *KILL_RUN)
    assert "recovered k-b-s0" in out and "1 up to date, 1 to run" in out, out
    assert [n for n, _, _ in _progress(out)] == ["k-b-s0"], out
    # The same metrics up to CPU training's thread-order noise: two threads make identical
    # runs differ at ~1e-8 relative (benchmarks/determinism.py, docs/results/learning-curve-*).
    def leaves(tree: dict, prefix: str = "") -> dict[str, float]:
        out: dict[str, float] = {}
        for k, v in tree.items():
            out.update(leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    got, want = leaves(_metrics(path)), leaves(expected)
    assert got.keys() == want.keys()
    assert got == pytest.approx(want, rel=1e-5, abs=1e-9)
    assert _temp_workspaces(path) == []
    doc = json.loads(_run(path, sys.executable, "-m", "dvc", "exp", "show", "--json"))
    assert {e.state for e in tables.parse_exp_show(doc).values()} == {"done"}
    assert "2 up to date, 0 to run" in _run(path, *KILL_RUN)


def test_forest_plot_draws_the_paired_differences(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Each panel's per-seed ticks, interval and mean equal differences computed from the JSON."""
    from ssl_lanes import table_plot

    doc = fixture_doc()
    spec = tables.find_spec("pretext", REPO / "tables")
    metrics = fixture_metrics(doc)
    fig = table_plot.forest_figure(tables.table_result(spec, doc))
    compared = [r for r in spec.rows if r.name != "baseline-terminal"]
    for ax, m in zip(fig.axes, spec.metrics, strict=True):
        scale = 100.0 if m.startswith("MR_") else 1.0
        lines = ax.get_lines()[:-1]  # the last one is the zero line
        assert len(lines) == 3 * len(compared)
        for i, row in enumerate(compared):
            diffs = [scale * (metrics[f"pretext-{row.name}-s{s}"][m]
                              - metrics[f"pretext-baseline-terminal-s{s}"][m]) for s in (0, 1)]
            ticks, bar, dot = lines[3 * i: 3 * i + 3]
            assert list(ticks.get_xdata()) == pytest.approx(diffs, rel=1e-9, abs=1e-12)
            mean = statistics.fmean(diffs)
            half = stats.t.ppf(0.975, 1) * statistics.stdev(diffs) / math.sqrt(2)
            assert list(bar.get_xdata()) == pytest.approx([mean - half, mean + half], abs=1e-9)
            assert list(dot.get_xdata()) == pytest.approx([mean], abs=1e-12)
            assert set(ticks.get_ydata()) == set(bar.get_ydata()) == set(dot.get_ydata())
    assert [t.get_text() for t in fig.axes[0].get_yticklabels()] == [
        f"{r.name} − baseline-terminal" for r in compared]

    out = tmp_path / "pretext.png"
    argv = ["table", "--tables", str(REPO / "tables"), "show", "pretext", "--from-json",
            str(FIXTURE), "--format", "png"]
    assert main([*argv, "-o", str(out)]) == 0
    png = out.read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    assert main([*argv, "-o", str(tmp_path / "again.png")]) == 0
    assert (tmp_path / "again.png").read_bytes() == png
    assert main(argv) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0


def test_rows_subset_keeps_the_references_it_needs(capsys: pytest.CaptureFixture[str]) -> None:
    fixes = tables.find_spec("fixes", REPO / "tables")
    sub = tables.select_rows(fixes, ["success-radius", "mask-metres"])
    assert [r.name for r in sub.rows] == ["mask", "mask-metres", "success", "success-radius"]
    assert [r.name for r in tables.select_rows(fixes, ["mask"]).rows] == ["mask"]
    with pytest.raises(ConfigError, match=r"fixes\.yaml: no row 'masks'"):
        tables.select_rows(fixes, ["masks"])

    argv = ["table", "--tables", str(REPO / "tables"), "show", "pretext", "--from-json",
            str(FIXTURE), "--format", "csv", "--rows", "d2i"]
    assert main(argv) == 0
    rows = read_csv(capsys.readouterr().out)
    assert [r["row"] for r in rows] == ["baseline-terminal", "d2i"]
    full = {r["row"]: r for r in read_csv(tables.render_table(
        tables.find_spec("pretext", REPO / "tables"), fixture_doc(), "csv"))}
    assert rows == [full["baseline-terminal"], full["d2i"]]
