"""`validate_root` / `main_validate` on clean and damaged dataset roots."""

from __future__ import annotations

import io
import shutil
import tarfile
from pathlib import Path

import numpy as np

from ssl_lanes.pipeline.argoverse import map_files as mf
from ssl_lanes.pipeline.constants import SPLIT_TARBALLS
from ssl_lanes.pipeline.types import City
from ssl_lanes.pipeline.validate import main_validate, validate_root


def test_clean_root(dataset_root: Path, capsys) -> None:
    report = validate_root(dataset_root)
    assert report.problems == []
    assert report.sequences == {"train": 3, "val": 1, "test": 1}
    assert report.cities == {"train": {"MIA": 1, "PIT": 2}, "val": {"MIA": 1}, "test": {"PIT": 1}}
    assert report.lanes == {"MIA": 5, "PIT": 5}
    # The tiny map cites a pruned lane 999 twice: a warning per city, not a problem.
    assert [(Path(p).name, m) for p, m in report.warnings] == [
        (mf.map_paths(".", c)[0].name, "2 predecessor/successor/neighbour reference(s) to lanes "
                                       "not in the map (ignored)") for c in City]
    assert main_validate(str(dataset_root)) == 0
    out = capsys.readouterr().out
    assert "train: 3 valid sequences (MIA 1, PIT 2)" in out and out.rstrip().endswith("OK")


def test_damaged_root_names_every_bad_file(dataset_root: Path, capsys) -> None:
    xml = mf.map_paths(dataset_root / "map_files", City.PIT)[0]
    xml.write_bytes(xml.read_bytes()[:-100])
    bad_csv = dataset_root / "val/data/8.csv"
    bad_csv.write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1.0,a,AGENT,x,2,MIA\n")
    assert main_validate(str(dataset_root)) == 1
    out = capsys.readouterr().out
    assert f"{xml}: malformed XML" in out
    assert f"{bad_csv}: cannot parse CSV" in out
    assert "FAILED: 2 problem(s)" in out
    report = validate_root(dataset_root)
    assert report.sequences["val"] == 1 and "PIT" not in report.lanes


def test_table_problems_and_missing_maps(dataset_root: Path) -> None:
    map_dir = dataset_root / "map_files"
    _, js, npy = mf.map_paths(map_dir, City.MIA)
    np.save(npy, np.zeros((4, 4)))  # one row short of the 5 lanes
    for p in mf.map_paths(map_dir, City.PIT):
        p.unlink()
    report = validate_root(dataset_root)
    assert (str(npy), f"4 rows but {js.name} has 5") in report.problems
    pit_xml = str(mf.map_paths(map_dir, City.PIT)[0])
    assert (pit_xml, "vector map is missing") in report.problems  # PIT sequences exist
    assert report.lanes == {}


def test_tarball_splits(dataset_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "tar_root"
    shutil.copytree(dataset_root / "map_files", root / "map_files")
    tarball = root / SPLIT_TARBALLS["train"]
    with tarfile.open(tarball, "w:gz") as tar:
        for name in ("2", "10", "100", "10"):  # id 10 twice
            data = (dataset_root / f"train/data/{name}.csv").read_bytes()
            info = tarfile.TarInfo(f"train/data/{name}.csv")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    report = validate_root(root)
    assert report.sequences == {"train": 3}
    assert report.problems == [(f"{tarball}:train/data/10.csv",
                                f"duplicate sequence id 10 (also {tarball}:train/data/10.csv)")]
    tarball.write_bytes(tarball.read_bytes()[:-40])
    report = validate_root(root)
    assert [p for p, _ in report.problems] == [str(tarball)]
    assert "corrupt or truncated tarball" in report.problems[0][1]


def test_many_problems_are_capped_and_empty_root(dataset_root: Path, tmp_path: Path,
                                                 capsys) -> None:
    for i in range(60):
        (dataset_root / f"train/data/{1000 + i}.csv").write_bytes(b"")
    assert main_validate(str(dataset_root)) == 1
    out = capsys.readouterr().out
    assert out.count(": empty file") == 50 and "... and 10 more" in out
    report = validate_root(tmp_path / "empty")
    assert report.exit_code == 1 and "not a folder" in report.problems[0][1]
    (tmp_path / "empty").mkdir()
    report = validate_root(tmp_path / "empty")
    assert [m for _, m in report.problems][0].startswith("no forecasting split found")
    assert all("no sequence uses this city" in m for _, m in report.warnings)
