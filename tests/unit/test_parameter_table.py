"""README's "Curation parameters" table against the code: every curation key is in it, and its default column
is the value the config dataclasses hold."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from curate.config import CurateConfig

README = Path(__file__).resolve().parents[2] / "README.md"
SECTIONS = ("keyframes", "search", "features", "descriptor", "split")
UNLISTED = {"descriptor.options"}  # free-form keyword options of a descriptor, not a parameter


def table_rows(readme: Path = README) -> dict[str, str]:
    """key -> the default column's backticked text, from the table under "### Curation parameters"."""
    text = readme.read_text()
    start = text.index("### Curation parameters")
    section = text[start:text.index("\n### ", start + 1)]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 5 or not cells[0].startswith("`"):
            continue
        key, default = cells[0].strip("`"), cells[3]
        match = re.fullmatch(r"`([^`]*)`", default)
        assert match, f"README row {key}: the default column {default!r} is not one `value`"
        assert key not in rows, f"README lists {key} twice"
        rows[key] = match.group(1)
    return rows


def code_defaults() -> dict[str, object]:
    config = CurateConfig()
    out = {}
    for section in SECTIONS:
        for field in dataclasses.fields(getattr(config, section)):
            key = f"{section}.{field.name}"
            if key not in UNLISTED:
                out[key] = getattr(getattr(config, section), field.name)
    return out


def test_the_table_lists_every_curation_parameter():
    rows, defaults = table_rows(), code_defaults()
    assert sorted(set(defaults) - set(rows)) == [], "keys missing from README's table"
    assert sorted(set(rows) - set(defaults)) == [], "README lists keys the config does not have"


@pytest.mark.parametrize("key", sorted(code_defaults()))
def test_the_default_column_is_the_codes(key):
    assert yaml.safe_load(table_rows()[key]) == code_defaults()[key], key


def test_a_wrong_or_missing_row_is_seen(tmp_path):
    """The checks can fail: a README whose beta default is off, or that lacks a row, is caught."""
    row = "| `search.beta` | not given | 0.1, halved without loop closures | `0.1` |"
    text = README.read_text()
    assert row in text
    (tmp_path / "wrong.md").write_text(text.replace(row, row.replace("`0.1` |", "`0.5` |")))
    assert yaml.safe_load(table_rows(tmp_path / "wrong.md")["search.beta"]) != code_defaults()["search.beta"]
    (tmp_path / "short.md").write_text(re.sub(r"(?m)^\| `search\.beta` \|.*\n", "", text))
    assert "search.beta" not in table_rows(tmp_path / "short.md")
