"""The learning curve: a branched S-step point is the S-step schedule itself; its summaries."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from ssl_lanes.errors import DataError
from ssl_lanes.params import Params, TrainParams
from ssl_lanes.testing import synthetic_shards
from ssl_lanes.train import curve
from ssl_lanes.train.predict import read_model_file
from ssl_lanes.train.trainer import run_training


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("curve")
    return synthetic_shards(base / "root", base / "shards", seed=4,
                            counts={"train": 12, "val": 4, "test": 2})


def _params(out: Path) -> Params:
    return Params(train=TrainParams(out=str(out), batch_size=2, num_workers=0))


@pytest.fixture
def one_thread():
    """CPU training is bit-reproducible with one intra-op thread only (with two, some reductions
    run in a varying order: `benchmarks/determinism.py`); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_a_branched_point_equals_its_schedule_trained_alone(shards: Path, tmp_path: Path,
                                                            one_thread: None) -> None:
    """Schedules 4 and 8: the 4-step model (trunk of 8 steps run to step 3, branch of 4 steps
    from there at lr_after) has exactly the weights of a plain 4-step run, and both points are
    recorded once; a second run finds them and trains nothing."""
    params = _params(tmp_path / "unused")
    records = tmp_path / "curve.json"
    points = curve.run_curve(params, shards, None, [4, 8], [0], tmp_path / "work", records,
                             progress=False)
    assert [(p.seed, p.steps) for p in points] == [(0, 4), (0, 8)]
    assert [p.trained_steps for p in points] == [3 + 1, 8 - 3]  # trunk to 3, branch 3 → 4
    alone = dataclasses.replace(params, train=dataclasses.replace(
        params.train, steps=4, out=str(tmp_path / "alone")))
    summary = run_training(alone, shards, None, results_dir=tmp_path / "live", progress=False)
    ref = read_model_file(summary.model_path)["state_dict"]
    got = read_model_file(tmp_path / "work" / "seed-0" / "steps-4" / "model.pt")["state_dict"]
    assert ref.keys() == got.keys()
    assert all(torch.equal(ref[k], got[k]) for k in ref)
    trunk = read_model_file(tmp_path / "work" / "seed-0" / "trunk" / "model.pt")["state_dict"]
    assert not all(torch.equal(ref[k], trunk[k]) for k in ref)
    again = curve.run_curve(params, shards, None, [4, 8], [0], tmp_path / "work", records,
                            progress=False)
    assert again == points
    header, read = curve.read_records(records)
    assert read == points and header["pretext"] == "none"


def _point(seed: int, steps: int, fde: float) -> curve.CurvePoint:
    metrics = {m: 0.5 for m in curve.METRICS} | {"minFDE_6": fde}
    return curve.CurvePoint(seed=seed, steps=steps, metrics=metrics, train_seconds=1.0,
                            trained_steps=steps, revision="r", key="k")


def test_levels_gain_and_the_chosen_schedule() -> None:
    # means 2.0, 1.5 (−25 %), 1.47 (−2 %), 1.46: the first doubling under 3 % is 1000 → 2000
    pts = [_point(s, n, v + d) for n, v in ((500, 2.0), (1000, 1.5), (2000, 1.47), (4000, 1.46))
           for s, d in ((0, -0.1), (1, 0.1))]
    lv = curve.levels(pts)
    assert [v.steps for v in lv] == [500, 1000, 2000, 4000]
    assert lv[0].gain is None
    assert lv[1].gain == pytest.approx(0.25) and lv[2].gain == pytest.approx(0.02)
    assert lv[1].std["minFDE_6"] == pytest.approx(math.sqrt(0.02))  # two values ±0.1
    assert curve.chosen_schedule(lv).steps == 1000
    assert curve.chosen_schedule(lv[:2]) is None
    # a gap (1000 → 4000) is not a doubling: no gain, no choice
    assert curve.levels([p for p in pts if p.steps != 2000])[2].gain is None


def test_detectable_effect_matches_the_t_formula() -> None:
    # t(0.975, 2) = 4.302653, t(0.8, 2) = 1.060660; t(0.975, 4) = 2.776445, t(0.8, 4) = 0.940965
    half3, mde3 = curve.detectable_effect(0.1, 3)
    assert half3 == pytest.approx(4.302653 * math.sqrt(2) * 0.1 / math.sqrt(3), rel=1e-6)
    assert mde3 == pytest.approx((4.302653 + 1.060660) * math.sqrt(2) * 0.1 / math.sqrt(3),
                                 rel=1e-6)
    half5, _ = curve.detectable_effect(0.1, 5)
    assert half5 == pytest.approx(2.776445 * math.sqrt(2) * 0.1 / math.sqrt(5), rel=1e-6)


def test_records_round_trip_and_bad_files_are_one_line_errors(tmp_path: Path) -> None:
    pts = [_point(1, 500, 1.2), _point(0, 500, 1.3)]
    path = tmp_path / "c.json"
    curve.write_records(path, {"pretext": "none"}, pts)
    header, read = curve.read_records(path)
    assert header == {"pretext": "none"} and [p.seed for p in read] == [0, 1]
    first = path.read_bytes()
    curve.write_records(path, header, read[::-1])
    assert path.read_bytes() == first  # same records, same bytes
    for text in ("[1, 2]", "{\"format\": \"other\"}", "\xff", "{"):
        path.write_bytes(text.encode("latin-1"))
        with pytest.raises(DataError) as err:
            curve.read_records(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value)
