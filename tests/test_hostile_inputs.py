"""Hostile inputs: each bad root ends in one clear line from both `validate` and `preprocess`.

Every case builds a small root from the `dataset_root` fixture (hand-built maps and CSVs), damages
one file, and runs both commands through the CLI: validate must name the file and exit 1,
preprocess must print one line naming it and exit non-zero without writing its output (or both
must accept the root, for the cases that are only warnings or fine as they are).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import pickle
import re
import subprocess
import sys
import tarfile
import typing
from pathlib import Path

import numpy as np
import pytest

from ssl_lanes.cli import main
from ssl_lanes.errors import ConfigError, DataError, MapError, OutputError
from ssl_lanes.files import atomic_write_bytes
from ssl_lanes.params import Params, load_params
from ssl_lanes.pipeline.argoverse import forecasting as fc
from ssl_lanes.pipeline.argoverse import map_files as mf
from ssl_lanes.pipeline.constants import MAP_DIR, SPLIT_DIRS, SPLIT_TARBALLS
from ssl_lanes.pipeline.shards import iter_scenes
from ssl_lanes.pipeline.types import City, CityMap
from ssl_lanes.pipeline.validate import validate_root

BOM = b"\xef\xbb\xbf"
TQDM = re.compile(r"^preprocess \w+: .*scene")  # the progress bar, not an error line


@dataclasses.dataclass
class Outcome:
    validate_code: int
    validate_out: str
    preprocess_code: int
    preprocess_err: list[str]  # stderr lines of preprocess
    out: Path

    def preprocess_error(self) -> str:
        """The one line preprocess printed (asserting there is exactly one, and no traceback)."""
        assert self.preprocess_code != 0
        assert len(self.preprocess_err) == 1, self.preprocess_err
        assert "Traceback" not in self.preprocess_err[0]
        return self.preprocess_err[0]


def run_both(root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], split: str,
             on_error: str = "fail", workers: int = 1) -> Outcome:
    """`ssl-lanes validate ROOT` and `ssl-lanes preprocess --split SPLIT` on the same root."""
    cfg = tmp_path / "params.yaml"
    cfg.write_text(f"preprocess:\n  on_error: {on_error}\n")
    capsys.readouterr()
    v = main(["--params", str(cfg), "validate", str(root)])
    v_out = capsys.readouterr().out
    out = tmp_path / "shards"
    p = main(["--params", str(cfg), "preprocess", "--split", split, "--root", str(root),
              "--out", str(out), "--workers", str(workers)])
    err = [line for line in capsys.readouterr().err.splitlines()
           if line.strip() and not TQDM.match(line)]
    return Outcome(v, v_out, p, err, out)


def problem_lines(report_text: str) -> list[str]:
    lines = report_text.splitlines()
    if not any(line.strip().startswith("problems (") for line in lines):
        return []
    start = next(i for i, line in enumerate(lines) if line.strip().startswith("problems ("))
    return [line.strip() for line in lines[start + 1:] if line.startswith("    ")]


def replace_field(path: Path, match: str, column: int, value: str) -> int:
    """Set `column` of the first line containing `match` to `value`; its 1-based line number."""
    lines = path.read_text().splitlines()
    n = next(i for i, line in enumerate(lines) if match in line)
    fields = lines[n].split(",")
    fields[column] = value
    lines[n] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    return n + 1


OTHERS = "00000000-0000-0000-0000-0000000b0001"


# --- 1. numbers stay finite and plausible -----------------------------------------------------


@pytest.mark.parametrize(("column", "value", "needle"), [
    (3, "1e300", "X 1e+300 is outside the plausible city extent"),
    (4, "-1e39", "Y -1e+39 is outside"),  # finite in float64, -inf in float32
    (3, "1000000.5", "X 1000000.5 is outside"),
    (3, "NaN", "X missing or not finite"),
    (4, "inf", "Y missing or not finite"),
    (3, "-Infinity", "X missing or not finite"),
])
def test_implausible_coordinate_fails_both(dataset_root: Path, tmp_path: Path, capsys,
                                           column: int, value: str, needle: str) -> None:
    bad = dataset_root / "train/data/10.csv"
    line = replace_field(bad, f",{OTHERS},OTHERS,", column, value)
    res = run_both(dataset_root, tmp_path, capsys, "train")
    assert res.validate_code == 1
    [problem] = problem_lines(res.validate_out)
    assert problem.startswith(f"{bad}: line {line}: {needle}")
    assert res.preprocess_error().endswith(problem)
    assert not res.out.joinpath("train").exists()


def test_coordinate_extent_boundary() -> None:
    rows = ["10.0,a,AGENT,{},-1000000.0,MIA", "10.1,a,AGENT,0.0,0.0,MIA"]
    text = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n" + "\n".join(rows) + "\n"
    seq = fc.parse_forecasting_csv(text.format("1000000.0").encode(), "1.csv")
    assert seq.xy[0].tolist() == [1e6, -1e6]
    with pytest.raises(DataError, match=r"^1\.csv: line 2: X 1000000\.0000001 is outside"):
        fc.parse_forecasting_csv(text.format("1000000.0000001").encode(), "1.csv")


def test_implausible_map_coordinate(tmp_path: Path, tiny_segments) -> None:
    xml = tmp_path / "m.xml"
    mf.write_vector_map(xml, tiny_segments)
    xml.write_text(xml.read_text().replace('x="5.0"', 'x="1e300"', 1))
    with pytest.raises(MapError, match="outside the plausible city extent"):
        mf.read_vector_map(xml)
    npy = tmp_path / "b.npy"
    np.save(npy, np.array([[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 1.0, 2e6]]))
    with pytest.raises(MapError, match="row 1 .* outside the plausible city extent"):
        mf.read_bbox_table(npy)


@pytest.mark.filterwarnings("error")  # no RuntimeWarning (overflow) on the way to the error
def test_extreme_values_give_one_short_line(tmp_path: Path, tiny_segments) -> None:
    header = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n"
    with pytest.raises(DataError, match=r"^1\.csv: TIMESTAMP gap of inf s between steps 0 and 1"):
        fc.parse_forecasting_csv(f"{header}-1e308,a,AGENT,0,0,MIA\n1e308,a,AGENT,0,0,MIA\n"
                                 .encode(), "1.csv")
    with pytest.raises(DataError, match="Expected 6 columns") as info:
        fc.parse_forecasting_csv(f"{header}10.0,a,AGENT,0,0,MIA{',x' * 100_000}\n".encode(),
                                 "1.csv")
    assert len(str(info.value)) < 400
    xml = tmp_path / "m.xml"
    mf.write_vector_map(xml, tiny_segments)
    xml.write_text(xml.read_text().replace('v="NONE"', f'v="{"N" * 1_000_000}"', 1))
    with pytest.raises(MapError, match="turn_direction is 'NNN") as info:
        mf.read_vector_map(xml)
    assert "\n" not in str(info.value) and len(str(info.value)) < 700


# --- 2. timestamps are 10 Hz -------------------------------------------------------------------


def _retimed(sequence_factory, timestamps: np.ndarray, seq_id: int = 10):
    seq = sequence_factory(seq_id, City.PIT)
    return dataclasses.replace(seq, timestamps=np.asarray(timestamps, dtype=np.float64))


T0 = 315969904.5
STEPS = np.arange(50)


@pytest.mark.parametrize(("timestamps", "needle"), [
    (T0 + 0.1 * STEPS + np.where(STEPS >= 20, 1.0, 0.0),  # a 1.1 s hole between steps 19, 20
     "TIMESTAMP gap of 1.1 s between steps 19 and 20"),
    (T0 + 1.0 * STEPS, "TIMESTAMP gap of 1 s between steps 0 and 1"),  # 1 Hz
    (T0 + 0.05 * STEPS, "TIMESTAMP gap of 0.05 s between steps 0 and 1"),  # 20 Hz
    (T0 + 0.1 * STEPS + np.where(STEPS >= 49, 0.1, 0.0),  # one dropped frame at the end
     "TIMESTAMP gap of 0.2 s between steps 48 and 49"),
    (T0 + 0.1 * STEPS + np.where(STEPS >= 7, 0.021, 0.0),  # just past the tolerance
     "TIMESTAMP gap of 0.121 s between steps 6 and 7"),
])
def test_timestamps_not_10hz_fail_both(dataset_root: Path, tmp_path: Path, capsys,
                                       sequence_factory, timestamps: np.ndarray,
                                       needle: str) -> None:
    bad = dataset_root / "train/data/10.csv"
    fc.write_forecasting_csv(bad, _retimed(sequence_factory, timestamps))
    res = run_both(dataset_root, tmp_path, capsys, "train")
    assert res.validate_code == 1
    [line] = problem_lines(res.validate_out)
    assert line.startswith(f"{bad}: {needle}") and "expected 0.1 s +/- 0.02 s (10 Hz)" in line
    assert res.preprocess_error().endswith(line)
    assert not res.out.joinpath("train").exists()


def test_jittered_10hz_timestamps_pass(dataset_root: Path, tmp_path: Path, capsys,
                                       sequence_factory) -> None:
    """Gaps of 0.1 s ± 19 ms (as jittered as the tolerance allows) and a timestamp written
    twice for two tracks are accepted; steps stay timestamp ranks."""
    rng = np.random.default_rng(0)
    gaps = 0.1 + rng.uniform(-0.019, 0.019, 49)
    gaps[:2] = (0.0805, 0.1195)
    ts = T0 + np.r_[0.0, np.cumsum(gaps)]
    path = dataset_root / "train/data/10.csv"
    fc.write_forecasting_csv(path, _retimed(sequence_factory, ts))
    seq = fc.parse_forecasting_csv(path.read_bytes(), str(path), 50)
    np.testing.assert_array_equal(seq.timestamps, ts)
    res = run_both(dataset_root, tmp_path, capsys, "train")
    assert (res.validate_code, res.preprocess_code) == (0, 0), res.preprocess_err
    assert res.validate_out.rstrip().endswith("OK")


def test_synthetic_generator_timestamps_pass(tmp_path: Path, capsys) -> None:
    root = tmp_path / "synth"
    assert main(["--params", str(tmp_path / "none.yaml"), "synth", "--profile", "tiny",
                 "--out", str(root), "--train", "4", "--val", "2", "--test", "2",
                 "--workers", "1"]) == 0
    report = validate_root(root)
    assert report.problems == [] and report.sequences == {"train": 4, "val": 2, "test": 2}


# --- 3. one sequence id, one file ---------------------------------------------------------------


def test_duplicate_sequence_id_in_folder_fails_both(dataset_root: Path, tmp_path: Path,
                                                    capsys) -> None:
    folder = dataset_root / "train/data"
    (folder / "0010.csv").write_bytes((folder / "10.csv").read_bytes())
    first, second = folder / "0010.csv", folder / "10.csv"  # listing order: (id, name)
    expected = f"{second}: duplicate sequence id 10 (also {first})"
    with pytest.raises(DataError) as info:
        fc.list_sequences(dataset_root, "train")
    assert str(info.value) == expected
    for on_error in ("fail", "skip"):
        res = run_both(dataset_root, tmp_path, capsys, "train", on_error=on_error)
        assert res.validate_code == 1 and problem_lines(res.validate_out) == [expected]
        assert res.preprocess_error().endswith(expected)
        assert not res.out.joinpath("train").exists()


def test_duplicate_sequence_id_in_tarball_fails_both(dataset_root: Path, tmp_path: Path,
                                                     capsys) -> None:
    root = tmp_path / "tar_root"
    root.mkdir()
    (root / MAP_DIR).symlink_to(dataset_root / MAP_DIR)
    tarball = root / SPLIT_TARBALLS["val"]
    data = (dataset_root / "val/data/7.csv").read_bytes()
    with tarfile.open(tarball, "w:gz") as tar:
        for name in ("7", "07"):
            info = tarfile.TarInfo(f"val/data/{name}.csv")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    expected = (f"{tarball}:val/data/07.csv: duplicate sequence id 7 "
                f"(also {tarball}:val/data/7.csv)")
    res = run_both(root, tmp_path, capsys, "val")
    assert res.validate_code == 1 and problem_lines(res.validate_out) == [expected]
    assert res.preprocess_error().endswith(expected)


# --- 4. deeply nested JSON ----------------------------------------------------------------------


@pytest.mark.parametrize("text", [
    "[" * 100_000 + "]" * 100_000,
    '{"0": ' + "{\"a\": " * 50_000 + "1" + "}" * 50_000 + "}",
])
def test_deeply_nested_table_index_fails_both(dataset_root: Path, tmp_path: Path, capsys,
                                              text: str) -> None:
    js = mf.map_paths(dataset_root / MAP_DIR, City.MIA)[1]
    js.write_text(text)
    with pytest.raises(MapError, match="nested too deeply"):
        mf.read_table_index(js)
    res = run_both(dataset_root, tmp_path, capsys, "val")  # val 7 is a MIA sequence
    assert res.validate_code == 1
    assert [line for line in problem_lines(res.validate_out) if "nested" in line] == [
        f"{js}: invalid JSON: nested too deeply"]
    assert res.preprocess_error().endswith(f"{js.resolve()}: invalid JSON: nested too deeply")


def test_deeply_nested_npy_header(tmp_path: Path) -> None:
    npy = tmp_path / "b.npy"
    np.save(npy, np.zeros((2, 4)))
    raw = npy.read_bytes()
    header = "{'descr': '<f8', 'fortran_order': False, 'shape': " + "(" * 3000 + ")" * 3000 + "}"
    header = header.ljust(((len(header) + 11) // 64 + 1) * 64 - 11) + "\n"
    npy.write_bytes(raw[:6] + b"\x02\x00" + len(header).to_bytes(4, "little")
                    + header.encode() + raw[-64:])
    with pytest.raises(MapError, match="not a numeric .npy array"):
        mf.read_bbox_table(npy)


# --- 5. a map error is not a sequence error ------------------------------------------------------


@pytest.mark.parametrize("workers", [1, 2])
def test_broken_map_fails_preprocess_even_under_skip(dataset_root: Path, tmp_path: Path,
                                                     capsys, workers: int) -> None:
    xml = mf.map_paths(dataset_root / MAP_DIR, City.PIT)[0]
    xml.write_bytes(xml.read_bytes()[:-100])
    res = run_both(dataset_root, tmp_path, capsys, "train", on_error="skip", workers=workers)
    assert res.validate_code == 1
    [line] = problem_lines(res.validate_out)
    assert line.startswith(f"{xml}: malformed XML")
    err = res.preprocess_error()
    assert err.endswith(f"{xml.resolve()}{line[len(str(xml)):]}")
    assert not res.out.joinpath("train").exists()


def test_skip_still_skips_sequence_errors_next_to_a_good_map(dataset_root: Path,
                                                             tmp_path: Path, capsys) -> None:
    bad = dataset_root / "train/data/10.csv"
    replace_field(bad, f",{OTHERS},OTHERS,", 3, "abc")
    res = run_both(dataset_root, tmp_path, capsys, "train", on_error="skip")
    assert res.validate_code == 1 and res.preprocess_code == 0
    assert "10.csv" in (res.out / "train/report.json").read_text()


def test_map_errors_are_data_errors_and_survive_pickling() -> None:
    err = pickle.loads(pickle.dumps(MapError("m/x.xml", "malformed XML")))
    assert type(err) is MapError and isinstance(err, DataError)
    assert (err.path, err.problem, str(err)) == ("m/x.xml", "malformed XML",
                                                 "m/x.xml: malformed XML")


# --- 6. self-referencing lanes warn; a UTF-8 BOM is accepted --------------------------------------


def test_lane_listed_as_its_own_successor_warns(dataset_root: Path, tmp_path: Path, capsys,
                                                tiny_segments, sequence_factory) -> None:
    """Validate warns (one line per map); preprocess keeps the self-loop as a lane-graph edge."""
    seq = sequence_factory(10, City.PIT)
    agent_19 = seq.xy[(seq.row_track == 0) & (seq.row_step == 19)][0]
    fc.write_forecasting_csv(dataset_root / "train/data/10.csv", dataclasses.replace(
        seq, xy=seq.xy - agent_19 + [15.0, 0.0]))  # the AGENT on lane 11 at step 19
    segs = list(tiny_segments)
    segs[1] = dataclasses.replace(segs[1], successors=(*segs[1].successors, segs[1].id))
    segs[2] = dataclasses.replace(segs[2], predecessors=(segs[2].id, *segs[2].predecessors))
    mf.write_map_files(dataset_root / MAP_DIR, CityMap.from_segments(City.PIT, segs))
    xml = mf.map_paths(dataset_root / MAP_DIR, City.PIT)[0]
    report = validate_root(dataset_root)
    assert report.problems == []
    assert [(p, m) for p, m in report.warnings if "themselves" in m] == [
        (str(xml), "2 lane(s) list themselves as their own successor or predecessor: "
                   "lane 11 (successor), lane 12 (predecessor)")]
    res = run_both(dataset_root, tmp_path, capsys, "train")
    assert (res.validate_code, res.preprocess_code) == (0, 0), res.preprocess_err
    [scene] = [s for s in iter_scenes(res.out / "train") if int(s["seq_id"]) == 10]
    row = {int(lane): i for i, lane in enumerate(scene["lane_ids"])}
    assert [row[11], row[11]] in scene["suc_pairs"].tolist()
    assert [row[12], row[12]] in scene["pre_pairs"].tolist()


def test_utf8_bom_before_header_is_accepted(dataset_root: Path, tmp_path: Path, capsys) -> None:
    plain = {p.name: p.read_bytes() for p in (dataset_root / "train/data").iterdir()}
    want = {int(n[:-4]): fc.parse_forecasting_csv(d, n, 50) for n, d in plain.items()}
    for name, data in plain.items():
        if name != "100.csv":  # a mix of files with and without a BOM in one batch
            data = BOM + data.replace(b"\n", b"\r\n") if name == "2.csv" else BOM + data
        (dataset_root / "train/data" / name).write_bytes(data)
    tarball = tmp_path / "tar_root" / SPLIT_TARBALLS["train"]
    tarball.parent.mkdir()
    with tarfile.open(tarball, "w:gz") as tar:
        for path in sorted((dataset_root / "train/data").iterdir()):
            info = tarfile.TarInfo(f"{SPLIT_DIRS['train']}/{path.name}")
            info.size = path.stat().st_size
            tar.addfile(info, io.BytesIO(path.read_bytes()))
    for root in (dataset_root, tarball.parent):
        got = list(fc.iter_split(root, "train"))
        assert sorted(s.seq_id for s in got) == sorted(want)
        for seq in got:
            ref = want[seq.seq_id]
            for name in ("timestamps", "object_types", "row_track", "row_step", "xy"):
                np.testing.assert_array_equal(getattr(seq, name), getattr(ref, name))
            assert (seq.city, seq.track_ids) == (ref.city, ref.track_ids)
    res = run_both(dataset_root, tmp_path, capsys, "train")
    assert (res.validate_code, res.preprocess_code) == (0, 0), res.preprocess_err


# --- 7. validate ends with its own exit code ------------------------------------------------------


def _bad_map_root(dataset_root: Path) -> Path:
    xml = mf.map_paths(dataset_root / MAP_DIR, City.PIT)[0]
    xml.write_bytes(xml.read_bytes()[:-100])
    return dataset_root


#: `ssl-lanes validate ROOT` with an exit handler that aborts the process (as a C++ static
#: destructor that meets a live pyarrow thread does): only a process that skips the runtime's
#: teardown still ends with validate's own exit code.
ABORT_AT_EXIT = """
import ctypes, sys
libc = ctypes.CDLL(None)
libc.__cxa_atexit(ctypes.cast(libc.abort, ctypes.c_void_p), None, None)
from ssl_lanes.cli import run
run(["validate", sys.argv[1]])
"""


def test_validate_exit_skips_the_teardown_that_aborts(dataset_root: Path) -> None:
    root = _bad_map_root(dataset_root)
    res = subprocess.run([sys.executable, "-c", ABORT_AT_EXIT, str(root)], capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 1, res.stderr
    assert res.stdout.rstrip().endswith("FAILED: 1 problem(s)") and "malformed XML" in res.stdout
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    assert 'ssl-lanes = "ssl_lanes.cli:run"' in pyproject  # the program is `run`, not `main`


@pytest.mark.slow
def test_validate_of_a_bad_map_never_aborts(dataset_root: Path) -> None:
    """60 runs of the real program on a root with one truncated map: exit 1 every time."""
    root = _bad_map_root(dataset_root)
    exe = Path(sys.executable).with_name("ssl-lanes")
    cmd = [str(exe)] if exe.is_file() else [sys.executable, "-m", "ssl_lanes.cli"]
    codes = []
    for _ in range(60):
        res = subprocess.run([*cmd, "validate", str(root)], capture_output=True, text=True,
                             timeout=300)
        assert "terminate called" not in res.stderr, res.stderr
        codes.append(res.returncode)
    assert codes == [1] * 60


# --- 8. the user's own files: one line, never a traceback -----------------------------------------


def _one_error_line(capsys: pytest.CaptureFixture[str], code: int, *needles: str) -> str:
    captured = capsys.readouterr()
    assert code == 2, captured
    [line] = captured.err.splitlines()
    assert "Traceback" not in captured.err and all(n in line for n in needles), line
    return line


#: Past the YAML parser's recursion limit (it recurses per level, RecursionError).
NESTED_YAML = "rows: " + "[" * 700 + "]" * 700 + "\n"


@pytest.mark.parametrize(("content", "needle"), [
    (b"title: caf\xe9\n", "not UTF-8 text (byte 0xe9 at offset 10)"),
    (NESTED_YAML.encode(), "nested too deeply"),
    (("rows: " + "[" * 70 + "]" * 70 + "\n").encode(), "nested too deeply"),
    (b"title: T\ndescription: d\nmetrics: [m]\nreference: [a]\nrows: [{name: a}]\n",
     "reference must be a row name, got ['a']"),
    (None, "is a folder, not a file"),
], ids=["not-utf8", "recursion", "depth-70", "reference-list", "folder"])
def test_bad_table_spec_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    content: bytes | None, needle: str) -> None:
    spec = tmp_path / "tables" / "t.yaml"
    spec.parent.mkdir()
    if content is None:
        spec.mkdir()
    else:
        spec.write_bytes(content)
    for argv in (["show", "t", "--from-json", str(tmp_path / "none.json")], ["list"]):
        code = main(["--params", str(tmp_path / "none.yaml"), "table", "--tables",
                     str(spec.parent), *argv])
        _one_error_line(capsys, code, str(spec), needle)


REPO = Path(__file__).resolve().parents[1]
EXP_SHOW = REPO / "tests" / "data" / "exp_show_pretext.json"
SHOW = ["table", "--tables", str(REPO / "tables"), "show", "pretext"]


@pytest.mark.parametrize(("doc", "needle"), [
    ('[{"rev": "r", "experiments": ["x"]}]',
     "[0].experiments[0]: expected a mapping, got a string"),
    ('[{"rev": "r", "experiments": {"a": 1}}]', "[0].experiments: expected a list, got a mapping"),
    ('[{"experiments": [{"revs": [7]}]}]', "[0].experiments[0].revs[0]: expected a mapping"),
    ('[{"experiments": [{"revs": [{"name": ["n"]}]}]}]', "name: expected a string, got a list"),
    ('[{"experiments": [{"revs": [{"name": "n", "data": []}]}]}]', "data: expected a mapping"),
    ('[{"experiments": [{"revs": [{"name": "n", "data": {"params": {"params.yaml": '
     '{"data": 3}}}}]}]}]', "params: expected a mapping, got an integer"),
    ('[{"experiments": [{"executor": "run", "revs": [{"name": "n"}]}]}]',
     "executor: expected a mapping, got a string"),
    ('[{"experiments": [{"revs": [{"name": "n", "data": {"metrics": [1]}}]}]}]',
     "metrics: expected a mapping, got a list"),
    ('["x"]', "[0]: expected a mapping, got a string"),
    ('{"rev": "r"}', "expected a list, got a mapping"),
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),  # past json's recursion limit
    ('[{"rev": "caf\xe9"}]', "not UTF-8 text"),
    ("[{]", "not valid JSON"),
], ids=["exp-str", "exps-map", "rev-int", "name-list", "data-list", "params-int", "executor-str",
        "metrics-list", "entry-str", "doc-map", "recursion", "not-utf8", "syntax"])
def test_malformed_exp_show_document_is_one_line(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str], doc: str,
                                                 needle: str) -> None:
    path = tmp_path / "show.json"
    path.write_bytes(doc.encode("latin-1") if "\xe9" in doc else doc.encode())
    code = main(["--params", str(tmp_path / "none.yaml"), *SHOW, "--from-json", str(path)])
    line = _one_error_line(capsys, code, f"{path}: ", needle)
    assert line.startswith(f"ssl-lanes table: error: {path}: "), line


def test_output_under_a_file_or_onto_a_folder_is_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("keep\n")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "inside").write_text("keep\n")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    base = ["--params", str(tmp_path / "none.yaml")]
    file = tmp_path / "file"
    for out, needle in ((file / "t.md", f"cannot write it: {file} is a file, not a folder"),
                        (file / "a" / "t.md", f"cannot write it: {file} is a file, not a folder"),
                        (tmp_path / "folder", "is a folder; name a file to write")):
        code = main([*base, *SHOW, "--from-json", str(EXP_SHOW), "-o", str(out)])
        _one_error_line(capsys, code, str(out), needle)
        code = main([*base, "submit", "--model", str(tmp_path / "none.pt"), "--out", str(out)])
        _one_error_line(capsys, code, str(out), needle)  # before the model is even read
        with pytest.raises(OutputError, match=re.escape(needle)):
            atomic_write_bytes(out, b"x")  # what every writer goes through
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before
    assert (tmp_path / "file").read_text() == "keep\n"


@pytest.mark.parametrize(("content", "needle"), [
    (b"train:\n  lr: 0.1 # \xff\n", "not UTF-8 text (byte 0xff at offset 19)"),
    (NESTED_YAML.replace("rows", "train").encode(), "nested too deeply"),
    (("train: " + "{a: " * 80 + "1" + "}" * 80 + "\n").encode(), "nested too deeply"),
    (None, "is a folder, not a file"),
], ids=["not-utf8", "recursion", "depth-80", "folder"])
def test_unreadable_params_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            content: bytes | None, needle: str) -> None:
    path = tmp_path / "params.yaml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    with pytest.raises(ConfigError, match=re.escape(needle)):
        load_params(path)
    code = main(["--params", str(path), "validate", str(tmp_path)])
    _one_error_line(capsys, code, f"{path}: ", needle)


def _numeric_fields(cls: type, prefix: str = "") -> list[tuple[str, type]]:
    """(dotted key, int or float) of every number field of the params, nested sections too;
    tuples of numbers as their item type."""
    out = []
    for name, hint in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(hint):
            out += _numeric_fields(hint, f"{prefix}{name}.")
            continue
        args = typing.get_args(hint) if typing.get_origin(hint) is not tuple else ()
        kinds = {t for t in (hint, *args, *typing.get_args(hint)) if t in (int, float)}
        if kinds:
            out.append((f"{prefix}{name}", float if float in kinds else int))
    return out


NUMERIC = _numeric_fields(Params)


def test_every_number_field_is_listed() -> None:
    keys = {k for k, _ in NUMERIC}
    assert {"train.lr", "train.epochs", "train.seed", "synth.seed", "preprocess.workers",
            "preprocess.pred_range", "pretrain.mask.ratio", "evaluate.noise_sigma",
            "model.num_preds", "loss.cls_weight", "maneuver_labels.n_init"} <= keys
    assert len(NUMERIC) > 70


@pytest.mark.parametrize(("key", "kind"), NUMERIC, ids=[k for k, _ in NUMERIC])
def test_a_nonsense_number_is_one_error_naming_file_and_key(tmp_path: Path, key: str,
                                                            kind: type) -> None:
    """NaN, ±inf and (every number field means a count, size, weight, rate, distance, angle,
    fraction or seed) negative values are refused when params.yaml is read; a pred_range item
    may be negative."""
    path = tmp_path / "params.yaml"
    *sections, name = key.split(".")
    is_tuple = key == "preprocess.pred_range"
    bad = [math.nan, math.inf, -math.inf] + ([] if is_tuple else [-1 if kind is int else -1.0])
    for value in bad:
        leaf = [-100.0, 100.0, -100.0, value] if is_tuple else value
        doc: dict = {name: leaf}
        for section in reversed(sections):
            doc = {section: doc}
        path.write_text(json.dumps(doc))  # JSON is YAML; NaN and Infinity read as .nan, .inf
        path.write_text(path.read_text().replace("-Infinity", "-.inf").replace(
            "Infinity", ".inf").replace("NaN", ".nan"))
        with pytest.raises(ConfigError) as err:
            load_params(path)
        msg = str(err.value)
        assert msg.startswith(f"{path}: ") and name in msg and "\n" not in msg, (value, msg)


@pytest.mark.parametrize(("text", "needle"), [
    ("train:\n  epochs: .nan\n", "train: epochs: expected a finite number, got nan"),
    ("train:\n  epochs: .inf\n", "train: epochs: expected a finite number, got inf"),
    ("train:\n  lr: .nan\n", "train: lr: expected a finite number, got nan"),
    ("train:\n  lr: 0\n", "train: lr: expected a value > 0, got 0.0"),
    ("train:\n  seed: -1\n", "train: seed: expected a value in [0, 4294967295], got -1"),
    ("synth:\n  seed: -1\n", "synth: seed: expected a value in [0, 4294967295], got -1"),
    ("preprocess:\n  workers: -1\n", "preprocess: workers: expected a value >= 0, got -1"),
    ("preprocess:\n  pred_range: [100, -100, -100, 100]\n", "x_min < x_max"),
])
def test_the_reported_values_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                         text: str, needle: str) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    code = main(["--params", str(path), "validate", str(tmp_path)])
    _one_error_line(capsys, code, f"{path}: ", needle)


# --- 9. --rows must name a row -----------------------------------------------------------------


@pytest.mark.parametrize("rows", [",", "", " , "])
def test_rows_naming_no_row_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        rows: str) -> None:
    for command in ("show", "run"):
        argv = ["table", "--tables", str(REPO / "tables"), command, "pretext", "--rows", rows]
        if command == "show":
            argv += ["--from-json", str(EXP_SHOW)]
        code = main(["--params", str(tmp_path / "none.yaml"), *argv])
        _one_error_line(capsys, code, "pretext.yaml: --rows names no row (rows: baseline, ")
