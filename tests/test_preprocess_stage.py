"""The preprocess stage on a synthetic root: determinism, bad input, skip reports, killing."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from ssl_lanes.cli import main
from ssl_lanes.errors import DataError
from ssl_lanes.params import PreprocessParams
from ssl_lanes.pipeline.argoverse import map_files
from ssl_lanes.pipeline.argoverse.dataset import ArgoverseDataset
from ssl_lanes.pipeline.preprocess.config import PreprocessConfig
from ssl_lanes.pipeline.preprocess.record import preprocess_scene, record_arrays
from ssl_lanes.pipeline.preprocess.stage import preprocess_split
from ssl_lanes.pipeline.shards import iter_scenes, shard_paths
from ssl_lanes.pipeline.synth.dataset import generate_dataset


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "root"
    generate_dataset(out, profile="tiny", seed=3, counts={"train": 60, "val": 12, "test": 8},
                     workers=1)
    return out


def params(out: Path, **kw: object) -> PreprocessParams:
    return PreprocessParams(out=str(out), shard_size=16, row_group_size=8, **kw)


def files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_shards_hold_what_preprocess_scene_computes(root: Path, tmp_path: Path) -> None:
    preprocess_split(root, "val", params(tmp_path), workers=1, progress=False)
    ds = ArgoverseDataset(root)
    expected = {s.seq_id: s for s in ds.iter_sequences("val")}
    scenes = list(iter_scenes(tmp_path / "val"))
    assert sorted(int(s["seq_id"]) for s in scenes) == sorted(expected)
    for scene in scenes[:4]:
        seq = expected[int(scene["seq_id"])]
        rec = preprocess_scene(seq, ds.city_map(seq.city), PreprocessConfig(), True)
        for name, want in record_arrays(rec).items():
            np.testing.assert_array_equal(scene[name], want, err_msg=name)
        assert scene["city"] == seq.city.value
        assert list(scene["track_ids"]) == [seq.track_ids[t] for t in rec.actors.track_idcs]
        np.testing.assert_array_equal(scene["orig"], rec.orig)


def test_same_inputs_give_identical_bytes_for_any_worker_count(root: Path, tmp_path: Path) -> None:
    preprocess_split(root, "train", params(tmp_path / "a"), workers=1, progress=False)
    preprocess_split(root, "train", params(tmp_path / "b"), workers=2, progress=False)
    a, b = files(tmp_path / "a/train"), files(tmp_path / "b/train")
    assert len(shard_paths(tmp_path / "a/train")) == 4  # 60 scenes / 16 per shard
    assert a == b
    meta = pq.ParquetFile(tmp_path / "a/train/part-00000.parquet")
    assert meta.metadata.num_row_groups == 2  # 16 scenes / 8 per row group


def test_map_parsing_is_reported_apart_from_the_per_scene_phases(
        root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A slow map parse lands in map_parse_seconds, not in compute; report.json has no time."""
    delay = 0.4

    def slow_build(*args: object, **kw: object) -> object:
        time.sleep(delay)
        return build(*args, **kw)

    build = map_files.build_city_map
    monkeypatch.setattr(map_files, "build_city_map", slow_build)
    map_files.clear_map_cache()
    try:
        report = preprocess_split(root, "val", params(tmp_path), workers=1, progress=False)
    finally:
        map_files.clear_map_cache()
    cities = {s.city for s in ArgoverseDataset(root).iter_sequences("val")}
    m = report.metrics()
    assert m["map_parse_seconds"] >= delay * len(cities) and m["startup_seconds"] >= 0
    assert report.phase_seconds["compute"] < delay
    assert m["ms_per_scene_by_phase"]["compute"] < 1e3 * delay / report.scenes
    saved = json.loads((tmp_path / "val/report.json").read_text())
    assert set(saved) == {"split", "scenes", "shards", "skipped"}


def test_test_split_has_no_future(root: Path, tmp_path: Path) -> None:
    preprocess_split(root, "test", params(tmp_path), workers=1, progress=False)
    table = pq.read_table(shard_paths(tmp_path / "test")[0])
    assert table.column("future").null_count == table.num_rows
    assert all("future" not in s for s in iter_scenes(tmp_path / "test"))


@pytest.fixture
def damaged(root: Path, tmp_path: Path) -> tuple[Path, Path]:
    copy = tmp_path / "damaged"
    shutil.copytree(root, copy)
    bad = sorted((copy / "val/data").glob("*.csv"))[3]
    lines = bad.read_text().splitlines()
    fields = lines[5].split(",")
    fields[3] = "not-a-number"
    lines[5] = ",".join(fields)
    bad.write_text("\n".join(lines) + "\n")
    return copy, bad


def test_bad_sequence_fails_with_its_file_name(damaged: tuple[Path, Path], tmp_path: Path) -> None:
    copy, bad = damaged
    with pytest.raises(DataError) as err:
        preprocess_split(copy, "val", params(tmp_path / "out"), workers=1, progress=False)
    assert bad.name in str(err.value)
    assert not (tmp_path / "out/val").exists()
    assert not list((tmp_path / "out").glob(".val.tmp-*"))


def test_cli_reports_bad_sequence_in_one_line(damaged: tuple[Path, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    copy, bad = damaged
    code = main(["--params", str(tmp_path / "none.yaml"), "preprocess", "--split", "val",
                 "--root", str(copy), "--out", str(tmp_path / "out"), "--workers", "2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0
    assert [line for line in err if bad.name in line] == err[-1:]
    assert "Traceback" not in "".join(err)
    assert not (tmp_path / "out/val").exists()


def test_skip_lists_bad_sequence_in_report(damaged: tuple[Path, Path], tmp_path: Path) -> None:
    copy, bad = damaged
    p = dataclasses.replace(params(tmp_path), on_error="skip")
    report = preprocess_split(copy, "val", p, workers=1, progress=False)
    assert report.scenes == 11 and [Path(s).name for s, _ in report.skipped] == [bad.name]
    text = (tmp_path / "val/report.json").read_text()
    assert bad.name in text and "not-a-number" in text  # the reason names the bad value
    ids = {int(s["seq_id"]) for s in iter_scenes(tmp_path / "val")}
    assert int(bad.stem) not in ids and len(ids) == 11


def test_data_errors_survive_worker_processes() -> None:
    err = pickle.loads(pickle.dumps(DataError("a/b.csv", "bad X")))
    assert isinstance(err, DataError) and (err.path, err.problem) == ("a/b.csv", "bad X")


def test_killed_run_then_rerun_is_byte_identical(root: Path, tmp_path: Path) -> None:
    clean = tmp_path / "clean"
    preprocess_split(root, "train", params(clean), workers=1, progress=False)
    out = tmp_path / "killed"
    cfg = tmp_path / "params.yaml"
    cfg.write_text("preprocess:\n  shard_size: 4\n  row_group_size: 2\n")
    cmd = [sys.executable, "-m", "ssl_lanes.cli", "--params", str(cfg), "preprocess",
           "--split", "train", "--root", str(root), "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not list(out.glob(".train.tmp-*/part-00001.parquet")) and time.monotonic() < deadline:
        time.sleep(0.005)
    killed = proc.poll() is None
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert killed, "the run finished before it could be killed"
    assert not (out / "train").exists()  # no partial output under the real name
    cfg.write_text("preprocess:\n  shard_size: 16\n  row_group_size: 8\n")
    assert main(["--params", str(cfg), "preprocess", "--split", "train", "--root", str(root),
                 "--out", str(out), "--workers", "1"]) == 0
    assert files(out / "train") == files(clean / "train")
    assert not list(out.glob(".train.tmp-*"))
