"""params.yaml parsing: defaults, strictness, and the CLI's one-line errors."""

from __future__ import annotations

import dataclasses
import typing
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
        # the stage's section is maneuver_labels, not one letter from the task's `maneuver`
        ("maneuvers:\n  seed: 1\n", "unknown key(s) maneuvers"),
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


def _choice_fields(cls: type, prefix: str = "") -> list[tuple[str, tuple]]:
    """(dotted key, allowed values) of every Literal-typed field, nested sections included."""
    out = []
    for name, hint in typing.get_type_hints(cls).items():
        if dataclasses.is_dataclass(hint):
            out += _choice_fields(hint, f"{prefix}{name}.")
            continue
        for t in (hint, *typing.get_args(hint)):
            if typing.get_origin(t) is typing.Literal:
                out.append((f"{prefix}{name}", typing.get_args(t)))
                break
    return out


CHOICES = _choice_fields(Params)


def test_every_str_field_is_a_path() -> None:
    """A field with a fixed set of values is a Literal (checked when the file is read); the only
    free strings are paths."""
    def strings(cls: type, prefix: str = "") -> list[str]:
        out = []
        for name, hint in typing.get_type_hints(cls).items():
            if dataclasses.is_dataclass(hint):
                out += strings(hint, f"{prefix}{name}.")
            elif str in (hint, *typing.get_args(hint)):
                out.append(f"{prefix}{name}")
        return out

    assert all(key.endswith((".out", ".root")) for key in strings(Params)), strings(Params)
    assert {"synth.profile", "preprocess.on_error", "mask.mode", "mask.ctr_units", "d2i.loss",
            "maneuver.class_weights", "success.positives", "train.device", "train.rotation",
            "pretrain.rotation", "pretrain.mask.mode", "evaluate.noise_target",
            "pretext"} <= {key for key, _ in CHOICES}


@pytest.mark.parametrize(("key", "allowed"), CHOICES, ids=[k for k, _ in CHOICES])
def test_a_bad_choice_is_one_error_naming_file_key_and_choices(tmp_path: Path, key: str,
                                                               allowed: tuple) -> None:
    path = tmp_path / "params.yaml"
    *sections, name = key.split(".")
    doc: dict = {name: "sideways"}
    for section in reversed(sections):
        doc = {section: doc}
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError) as err:
        load_params(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: {': '.join(key.split('.'))}: expected "), msg
    assert all(str(a) in msg for a in allowed) and "\n" not in msg
    for value in allowed:  # and every allowed value is accepted
        doc = {name: value}
        for section in reversed(sections):
            doc = {section: doc}
        path.write_text(yaml.safe_dump(doc))
        load_params(path)


def test_a_section_check_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "params.yaml"
    for text in ("evaluate:\n  noise_sigma: -0.5\n", "evaluate:\n  noise_prob: 1.5\n"):
        path.write_text(text)
        with pytest.raises(ConfigError, match=r"noise_sigma must be >= 0 and noise_prob in") as err:
            load_params(path)
        assert str(err.value).startswith(f"{path}: ")
