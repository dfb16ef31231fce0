"""Every committed result re-renders, byte for byte, from its committed records file.

docs/results/ holds, per result, a records file (the per-seed numbers) and what is rendered from
it: the CSV, the PNG, the LaTeX and the Markdown table inside the prose document (between
`<!-- rendered: ... -->` and `<!-- end rendered -->`). No experiment or DVC state is needed.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ssl_lanes.train import curve

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
_BLOCK = re.compile(r"<!-- rendered: (?P<cmd>[^>]*) -->\n(?P<body>.*?)<!-- end rendered -->\n",
                    re.S)


def rendered_blocks(doc: Path) -> list[tuple[str, str]]:
    """(command, text) of each rendered block of a Markdown document."""
    return [(m.group("cmd").strip(), m.group("body")) for m in
            _BLOCK.finditer(doc.read_text(encoding="utf-8"))]


CURVES = sorted(RESULTS.glob("learning-curve-*.json"))


@pytest.mark.parametrize("records", CURVES, ids=[p.stem for p in CURVES])
def test_learning_curve_re_renders_from_its_records(records: Path) -> None:
    header, points = curve.read_records(records)
    assert points, f"{records} has no points"
    stem = records.with_suffix("")
    assert stem.with_suffix(".csv").read_text(encoding="utf-8") == curve.render_csv(points)
    assert stem.with_suffix(".png").read_bytes() == curve.render_png(header, points)
    blocks = rendered_blocks(stem.with_suffix(".md"))
    assert [cmd for cmd, _ in blocks] == [f"ssl-lanes curve show --records "
                                          f"docs/results/{records.name}"]
    assert blocks[0][1] == curve.render_md(header, points)


def test_rendered_blocks_are_found(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("intro\n<!-- rendered: cmd a -->\n| 1 |\n<!-- end rendered -->\nrest\n"
                   "<!-- rendered: cmd b -->\nB\n<!-- end rendered -->\n")
    assert rendered_blocks(doc) == [("cmd a", "| 1 |\n"), ("cmd b", "B\n")]
