"""Forecasting CSVs: parsing (single and batched), writing, folder and tarball split readers."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import numpy as np
import pytest

from ssl_lanes.errors import DataError
from ssl_lanes.pipeline.argoverse import forecasting as fc
from ssl_lanes.pipeline.argoverse.dataset import ArgoverseDataset
from ssl_lanes.pipeline.constants import SPLIT_TARBALLS
from ssl_lanes.pipeline.types import City, ForecastingSequence, Split

HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n"
A, B, C = "aaaa-agent", "00000000-0000-0000-0000-000000000000", "cccc-other"


def same_sequence(a: ForecastingSequence, b: ForecastingSequence, exact_source: bool = False
                  ) -> None:
    assert (a.seq_id, a.city, a.track_ids) == (b.seq_id, b.city, b.track_ids)
    for name in ("timestamps", "object_types", "row_track", "row_step", "xy"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    if exact_source:
        assert a.source == b.source


def csv(rows: list[str], header: str = HEADER) -> bytes:
    return (header + "".join(r + "\n" for r in rows)).encode()


def rows_for(steps: int = 3, city: str = "MIA") -> list[str]:
    """AGENT and AV at every step, OTHERS at the last step only, listed AV/OTHERS/AGENT."""
    out = []
    for s in range(steps):
        t = 10.0 + 0.1 * s
        out.append(f"{t!r},{B},AV,{100 + s}.5,{-s}.25,{city}")
        if s == steps - 1:
            out.append(f"{t!r},{C},OTHERS,7.0,8.0,{city}")
        out.append(f"{t!r},{A},AGENT,{s}.0,{2 * s}.0,{city}")
    return out


def test_parse_hand_written_csv() -> None:
    """Steps are timestamp ranks, the AGENT is track 0, other tracks sorted by TRACK_ID, rows
    sorted by (track, step) — checked on a file whose rows are in none of those orders."""
    rows = rows_for(3)
    rows = rows[3:] + rows[:3]  # timestamps out of order
    seq = fc.parse_forecasting_csv(csv(rows), "some/dir/0042.csv", expected_steps=3)
    assert seq.seq_id == 42 and seq.city is City.MIA and seq.source == "some/dir/0042.csv"
    np.testing.assert_array_equal(seq.timestamps, [10.0, 10.1, 10.0 + 0.2])
    assert seq.track_ids == (A, B, C)
    assert seq.object_types.tolist() == [0, 1, 2]
    assert seq.row_track.tolist() == [0, 0, 0, 1, 1, 1, 2]
    assert seq.row_step.tolist() == [0, 1, 2, 0, 1, 2, 2]
    np.testing.assert_array_equal(seq.xy, [[0, 0], [1, 2], [2, 4], [100.5, 0.25],
                                           [101.5, -1.25], [102.5, -2.25], [7, 8]])
    assert (seq.row_track.dtype, seq.row_step.dtype, seq.object_types.dtype) == (
        np.int32, np.int16, np.int8)


def test_negative_and_signed_zero_timestamps() -> None:
    """Steps rank timestamps numerically: negatives first, and -0.0 is the same time as 0.0."""
    rows = [f"{t},{A},AGENT,{i}.0,0.0,PIT" for i, t in enumerate(["0.1", "-0.0", "-0.2", "-.1"])]
    rows.append(f"0.0,{B},AV,9.0,9.0,PIT")
    seq = fc.parse_forecasting_csv(csv(rows), "1.csv", expected_steps=4)
    np.testing.assert_array_equal(seq.timestamps, [-0.2, -0.1, 0.0, 0.1])
    assert seq.row_step.tolist() == [0, 1, 2, 3, 2]
    np.testing.assert_array_equal(seq.xy[:4, 0], [2.0, 3.0, 1.0, 0.0])


def test_write_then_parse_is_exact_and_rewrite_byte_identical(tmp_path: Path,
                                                             sequence_factory) -> None:
    seq = sequence_factory(5)
    path = tmp_path / "5.csv"
    fc.write_forecasting_csv(path, seq)
    back = fc.parse_forecasting_csv(path.read_bytes(), str(path), 50)
    same_sequence(back, seq)
    fc.write_forecasting_csv(tmp_path / "again.csv", back)
    assert (tmp_path / "again.csv").read_bytes() == path.read_bytes()


def test_written_layout_is_the_released_one(tmp_path: Path, sequence_factory) -> None:
    seq = sequence_factory(0)
    text = fc.forecasting_csv_bytes(seq).decode()
    lines = text.splitlines()
    assert lines[0] == HEADER.strip()
    assert lines[1] == ("315969904.5,00000000-0000-0000-0000-0000000a9e47,AGENT,"
                        "2570.1289062,1253.2581787,PIT")
    stamps = [float(line.split(",")[0]) for line in lines[1:]]
    assert stamps == sorted(stamps)
    assert len(lines) - 1 == len(seq.xy) and text.endswith("\n")


def test_written_csv_loads_with_pandas(tmp_path: Path, sequence_factory) -> None:
    pd = pytest.importorskip("pandas")
    seq = sequence_factory(3)
    path = tmp_path / "3.csv"
    fc.write_forecasting_csv(path, seq)
    df = pd.read_csv(path)
    assert list(df.columns) == list(fc.HEADER.split(","))
    assert len(df) == len(seq.xy)
    assert df["TIMESTAMP"].dtype == np.float64 and df["X"].dtype == np.float64
    agent = df[df["OBJECT_TYPE"] == "AGENT"]
    np.testing.assert_array_equal(agent[["X", "Y"]].to_numpy(), seq.track_xy(0)[1])


def _replace(rows: list[str], i: int, col: int, value: str) -> list[str]:
    out = list(rows)
    fields = out[i].split(",")
    fields[col] = value
    out[i] = ",".join(fields)
    return out


GOOD = rows_for(3)
BAD_CASES = [
    (b"", "empty file"),
    (b"\n\n", "empty file"),
    (HEADER.encode(), "no data rows"),
    (csv(GOOD, "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y\n"), "missing CITY_NAME"),
    (csv(GOOD, "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME,Z\n"), "unexpected 'Z'"),
    (csv(GOOD, "TRACK_ID,TIMESTAMP,OBJECT_TYPE,X,Y,CITY_NAME\n"), "header is"),
    (csv(GOOD[:-1] + [GOOD[-1] + ",3"]), "Expected 6 columns, got 7"),
    (csv(GOOD[:2] + [""] + GOOD[2:]), "line 4: TIMESTAMP, X, Y missing"),  # blank line
    (csv(_replace(GOOD, 1, 3, "abc")), "cannot parse CSV"),
    (csv(_replace(GOOD, 0, 0, "12:00")), "cannot parse CSV"),
    (csv(_replace(GOOD, 4, 4, "NaN")), "line 6: Y missing or not finite"),
    (csv(_replace(GOOD, 2, 3, "")), "line 4: X missing or not finite"),
    (csv(_replace(GOOD, 2, 0, "inf")), "line 4: TIMESTAMP missing or not finite"),
    (csv([r for r in GOOD if "AGENT" not in r]), "no AGENT track"),
    (csv([r.replace("OTHERS", "AGENT") for r in GOOD]), "2 AGENT tracks"),
    (csv(_replace(GOOD, 0, 2, "CAR")), "line 2: unknown OBJECT_TYPE 'CAR'"),
    (csv([r.replace("MIA", "NYC") for r in GOOD]), "unknown CITY_NAME 'NYC'"),
    (csv(_replace(GOOD, 3, 5, "PIT")), "mixed CITY_NAME values MIA, PIT"),
    (csv(GOOD[:-1]), "AGENT observed at 2 of 3 timestamps"),
    (csv(GOOD + [GOOD[0]]), f"duplicate rows for TRACK_ID '{B}' at TIMESTAMP 10.0 (lines 2 and"),
    (csv(_replace(GOOD, 0, 2, "OTHERS")), f"TRACK_ID '{B}' has more than one OBJECT_TYPE"),
    (csv(GOOD + [f"10.0,{A},OTHERS,1.0,1.0,MIA"]), f"TRACK_ID '{A}' has more than one"),
    (csv(_replace(GOOD, 0, 1, "")), "line 2: empty TRACK_ID"),
    (csv(GOOD).replace(b"\n", b"\r"), "bare CR"),
    (b"\xef\xbb\xbf" + csv(GOOD).replace(b"\n", b"\r"), "bare CR"),
    (csv(_replace(GOOD, 1, 3, "1e300")), "line 3: X 1e+300 is outside the plausible city extent"),
    (csv(_replace(GOOD, 3, 4, "-2e6")), "line 5: Y -2000000.0 is outside the plausible"),
    (csv([("10.5" + r[4:]) if r.startswith("10.2,") else r for r in GOOD]),
     "TIMESTAMP gap of 0.4 s between steps 1 and 2 (10.1 to 10.5); expected 0.1 s +/- 0.02 s"),
]


@pytest.mark.parametrize(("data", "needle"), BAD_CASES)
def test_bad_csv_raises_data_error_naming_file(data: bytes, needle: str) -> None:
    with pytest.raises(DataError) as info:
        fc.parse_forecasting_csv(data, "train/data/1234.csv", expected_steps=3)
    assert "1234.csv" in str(info.value)
    assert needle in info.value.problem


@pytest.mark.parametrize(("steps", "expected", "needle"), [
    (49, 50, "49 timestamps, expected 50"), (21, 20, "21 timestamps, expected 20")])
def test_wrong_number_of_timestamps(steps: int, expected: int, needle: str) -> None:
    with pytest.raises(DataError, match=needle):
        fc.parse_forecasting_csv(csv(rows_for(steps)), "9.csv", expected)
    assert fc.parse_forecasting_csv(csv(rows_for(steps)), "9.csv").num_steps == steps


@pytest.mark.parametrize("source", ["abc.csv", "data/12a.csv", "-3.csv", "x.tar.gz:val/data/.csv"])
def test_non_integer_stem(source: str) -> None:
    with pytest.raises(DataError, match="not an integer id") as info:
        fc.parse_forecasting_csv(csv(GOOD), source)
    assert info.value.path == source


ARROW_ERRORS = ("cannot parse CSV", "Expected 6 columns")


@pytest.mark.parametrize("one_call", [True, False])
def test_batch_equals_single_parses(monkeypatch, one_call: bool) -> None:
    """Each file's result (or error) in a batch equals its own parse. With only problems the
    batch checks itself, the whole batch is one pyarrow call; a file that breaks that call (or
    whose rows cannot be counted by its newlines) sends the batch to one call per file."""
    files = [(f"d/{i}.csv", csv(rows_for(3, "PIT" if i % 2 else "MIA"))) for i in range(6)]
    files += [(f"d/{100 + i}.csv", data) for i, (data, needle) in enumerate(BAD_CASES)
              if one_call != any(n in needle for n in ARROW_ERRORS)]
    files.append(("d/7.csv", csv(rows_for(4))))  # wrong step count, between bad ones
    files.append(("d/8.csv", csv(rows_for(3)).replace(b"\n", b"\r\n")))
    files.append(("d/10.csv", b"\xef\xbb\xbf" + csv(rows_for(3))))  # a UTF-8 BOM: accepted
    if not one_call:  # a quoted newline: more lines than rows
        files.append(("d/9.csv", csv(GOOD[:1] + ['10.0,"x\ny",OTHERS,1,1,MIA'] + GOOD[1:])))
    order = np.random.default_rng(3).permutation(len(files))
    files = [files[i] for i in order]
    calls = []
    real = fc._read_table
    monkeypatch.setattr(fc, "_read_table", lambda body: calls.append(1) or real(body))
    batch = fc.parse_forecasting_batch(files, 3)
    assert (len(calls) == 1) == one_call
    for (source, data), got in zip(files, batch, strict=True):
        try:
            want = fc.parse_forecasting_csv(data, source, 3)
        except DataError as e:
            assert isinstance(got, DataError) and (got.path, got.problem) == (e.path, e.problem)
        else:
            assert isinstance(got, ForecastingSequence), got
            same_sequence(got, want, exact_source=True)
    assert sum(isinstance(r, ForecastingSequence) for r in batch) == 8 + (not one_call)
    assert fc.parse_forecasting_batch([], 3) == []


def _write_tarball(path: Path, root: Path, split_dir: str, prefix: str, order: list[int]) -> None:
    with tarfile.open(path, "w:gz") as tar:
        for folder in (prefix + split_dir.split("/")[0], prefix + split_dir):
            info = tarfile.TarInfo(folder)
            info.type = tarfile.DIRTYPE
            tar.addfile(info)
        for i in order:
            data = (root / split_dir / f"{i}.csv").read_bytes()
            info = tarfile.TarInfo(f"{prefix}{split_dir}/{i}.csv")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
        junk = tarfile.TarInfo(f"{prefix}{split_dir}/README.txt")
        tar.addfile(junk, io.BytesIO(b""))


def test_folder_split_sorted_numerically(dataset_root: Path) -> None:
    refs = fc.list_sequences(dataset_root, "train")
    assert [r.seq_id for r in refs] == [2, 10, 100]
    seqs = list(fc.iter_split(dataset_root, Split.TRAIN))
    assert [s.seq_id for s in seqs] == [2, 10, 100]
    assert [s.city for s in seqs] == [City.MIA, City.PIT, City.PIT]
    assert [s.source for s in seqs] == [r.source for r in refs]
    batches = list(fc.iter_split_batches(dataset_root, "train", batch_size=2))
    assert [len(b) for b in batches] == [2, 1]
    assert [s.num_steps for s in fc.iter_split(dataset_root, "test")] == [20]


@pytest.mark.parametrize("prefix", ["", "./", "argoverse-forecasting/"])
def test_tarball_yields_the_folder_sequences(dataset_root: Path, sequence_factory,
                                             prefix: str) -> None:
    tarball = dataset_root.parent / "tar_root" / SPLIT_TARBALLS["train"]
    tarball.parent.mkdir()
    _write_tarball(tarball, dataset_root, "train/data", prefix, [100, 2, 10])
    from_folder = list(fc.iter_split(dataset_root, "train"))
    from_tar = list(fc.iter_split(tarball.parent, "train"))
    assert [s.seq_id for s in from_tar] == [100, 2, 10]  # archive order
    for a, b in zip(sorted(from_tar, key=lambda s: s.seq_id), from_folder, strict=True):
        same_sequence(a, b)
    assert from_tar[0].source == f"{tarball}:{prefix}train/data/100.csv"
    assert [r.seq_id for r in fc.list_sequences(tarball.parent, "train")] == [2, 10, 100]
    same_sequence(from_tar[1], sequence_factory(2, City.MIA))


def test_folder_wins_over_tarball_and_missing_split(dataset_root: Path) -> None:
    (dataset_root / SPLIT_TARBALLS["val"]).write_bytes(b"not a tarball")
    assert fc.split_source(dataset_root, "val") == dataset_root / "val/data"
    with pytest.raises(DataError, match="no train split"):
        fc.list_sequences(dataset_root / "nowhere", "train")


@pytest.mark.parametrize("damage", ["truncate", "garbage", "tail"])
def test_corrupt_tarball_raises_data_error(dataset_root: Path, damage: str) -> None:
    root = dataset_root.parent / "tar_root"
    root.mkdir()
    tarball = root / SPLIT_TARBALLS["train"]
    _write_tarball(tarball, dataset_root, "train/data", "", [2, 10, 100])
    data = tarball.read_bytes()
    tarball.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"\x1f\x8b" + b"x" * 500,
                         "tail": data[:-12]}[damage])
    for read in (lambda: list(fc.iter_split(root, "train")),
                 lambda: fc.list_sequences(root, "train")):
        with pytest.raises(DataError) as info:
            read()
        assert info.value.path == str(tarball)
        assert "corrupt or truncated tarball" in info.value.problem


def test_bad_file_in_split_raises_and_bad_stem_is_named(dataset_root: Path) -> None:
    (dataset_root / "train/data/55.csv").write_bytes(b"TIMESTAMP\n1\n")
    with pytest.raises(DataError) as info:
        list(fc.iter_split(dataset_root, "train"))
    assert info.value.path.endswith("55.csv")
    (dataset_root / "train/data/55.csv").unlink()
    (dataset_root / "train/data/seq.csv").write_bytes(b"")
    with pytest.raises(DataError, match="not an integer id"):
        fc.list_sequences(dataset_root, "train")
    refs, bad = fc.scan_split(dataset_root, "train")
    assert [r.seq_id for r in refs] == [2, 10, 100] and bad[0].path.endswith("seq.csv")


def test_dataset_adapter(dataset_root: Path) -> None:
    ds = ArgoverseDataset(dataset_root)
    (dataset_root / "test_obs").rename(dataset_root / "elsewhere")
    assert ds.splits() == [Split.TRAIN, Split.VAL]
    assert ds.map_dir == dataset_root / "map_files"
    assert [r.seq_id for r in ds.sequences("train")] == [2, 10, 100]
    assert [s.seq_id for s in ds.iter_sequences("val")] == [7]
    assert [[s.seq_id for s in b] for b in ds.iter_batches("train", 2)] == [[2, 10], [100]]
    city_map = ds.city_map("PIT")
    assert city_map is ds.city_map(City.PIT) and city_map.num_lanes == 5
