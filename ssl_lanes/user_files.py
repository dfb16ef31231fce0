"""Reading the files a user hands the CLI: params.yaml, table specs, saved `dvc exp show --json`
documents. Every problem — missing, a folder, not UTF-8, not YAML or JSON, nested too deeply, a
value of the wrong type — is one `ConfigError` line that names the file (and the key).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError

#: Deepest nesting of mappings and lists accepted (the project's files use fewer than 6 levels);
#: deeper documents are refused before any recursive code (a YAML dump, DVC) sees them.
MAX_DEPTH = 64

_KINDS = {dict: "a mapping", list: "a list", str: "a string", int: "an integer",
          float: "a number", bool: "true or false", type(None): "null"}


def read_text(path: str | Path) -> str:
    """The file's text, decoded as UTF-8 (a leading byte-order mark dropped)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a folder, not a file") from None
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset "
                          f"{exc.start})") from None
    return text.removeprefix("\ufeff")


def _check_depth(value: Any, path: Path) -> Any:
    stack = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, (dict, list)):
            if depth > MAX_DEPTH:
                raise ConfigError(f"{path}: nested too deeply (more than {MAX_DEPTH} levels)")
            children = node.values() if isinstance(node, dict) else node
            stack.extend((c, depth + 1) for c in children)
    return value


def read_yaml(path: str | Path) -> Any:
    """The file parsed as YAML (safe loader)."""
    p = Path(path)
    text = read_text(p)
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML ({' '.join(str(exc).split())})") from None
    except RecursionError:
        raise ConfigError(f"{p}: nested too deeply (more than {MAX_DEPTH} levels)") from None
    return _check_depth(value, p)


def read_json(path: str | Path) -> Any:
    """The file parsed as JSON."""
    p = Path(path)
    text = read_text(p)
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{p}: not valid JSON ({exc})") from None
    except RecursionError:
        raise ConfigError(f"{p}: nested too deeply (more than {MAX_DEPTH} levels)") from None
    return _check_depth(value, p)


def kind_of(value: Any) -> str:
    """'a mapping', 'a list', ... for error messages."""
    return _KINDS.get(type(value), type(value).__name__)


def expect(value: Any, kind: type | tuple[type, ...], where: str) -> Any:
    """`value` when it is of `kind` (`bool` is never an `int` or `float` here), else a
    `ConfigError`: "`where`: expected a mapping, got a list"."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = isinstance(value, kinds) and not (
        isinstance(value, bool) and bool not in kinds)
    if not ok:
        want = " or ".join(_KINDS.get(k, k.__name__) for k in kinds)
        raise ConfigError(f"{where}: expected {want}, got {kind_of(value)}")
    return value


def read_versioned_json(path: str | Path, fmt: str, version: int) -> dict:
    """A JSON document `{"format": fmt, "version": version, ...}` written by this project
    (records files); a one-line `DataError` naming the file otherwise."""
    from .errors import DataError

    p = Path(path)
    try:
        doc = json.loads(p.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise DataError(p, f"not a readable JSON records file ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise DataError(p, f"not a {fmt} file")
    if doc.get("version") != version:
        raise DataError(p, f"records version {doc.get('version')!r}, this code reads {version}")
    return doc
