"""params.yaml parsing: defaults, strictness, and the CLI's one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from ssl_lanes.cli import main
from ssl_lanes.errors import ConfigError
from ssl_lanes.params import Params, load_params

REPO = Path(__file__).resolve().parents[1]


def test_repo_params_match_dataclass_defaults() -> None:
    assert load_params(REPO / "params.yaml") == Params()


def test_missing_file_gives_defaults(tmp_path: Path) -> None:
    assert load_params(tmp_path / "absent.yaml") == Params()


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("synth:\n  seeed: 3\n", "unknown key(s) seeed"),
        ("nonsense: 1\n", "unknown key(s) nonsense"),
        ("synth:\n  seed: three\n", "seed: expected int"),
        ("synth:\n  train: 1.5\n", "train: expected int | NoneType"),
        ("synth: [1, 2]\n", "expected a mapping"),
        ("synth: {seed: 1\n", "not valid YAML"),
    ],
)
def test_bad_params_name_file_and_key(tmp_path: Path, text: str, needle: str) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_params(path)
    assert needle in str(err.value)
    assert str(path) in str(err.value)


def test_overrides_are_typed(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({"synth": {"seed": 7, "train": 12}, "data": {"root": "x"}}))
    p = load_params(path)
    assert (p.synth.seed, p.synth.train, p.synth.val, p.data.root) == (7, 12, None, "x")


def test_cli_prints_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "params.yaml"
    bad.write_text("synth:\n  seed: three\n")
    code = main(["--params", str(bad), "synth", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code != 0
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()
