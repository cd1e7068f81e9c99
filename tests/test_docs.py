"""The docs where readers look: a short README, links that lead somewhere, and
no section named after an issue number (docs/development.md, "Layout").

The link and heading readers are docs/build_api.py's, the ones ``make docs``
checks with, so the test and the build agree on what a link is.
"""

from __future__ import annotations

import importlib.util
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").glob("*.md"))
RESULTS = sorted((ROOT / "results").glob("*.md"))
MAX_README_LINES = 200


def _build_api():
    spec = importlib.util.spec_from_file_location(
        "build_api", ROOT / "docs" / "build_api.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


build_api = _build_api()


def _name(path: pathlib.Path) -> str:
    return str(path.relative_to(ROOT))


def test_readme_is_at_most_200_lines():
    lines = len(README.read_text().splitlines())
    assert lines <= MAX_README_LINES, f"README.md has {lines} lines"


def test_readme_links_every_docs_page():
    linked = {t.partition("#")[0] for t in build_api.relative_links(README.read_text())}
    missing = [_name(p) for p in PAGES if _name(p) not in linked]
    assert not missing, f"README.md does not link {missing}"


@pytest.mark.parametrize("path", [README, *PAGES], ids=_name)
def test_every_relative_link_points_at_an_existing_file(path):
    assert build_api.broken_links([path]) == []


def test_the_link_checker_catches_a_missing_file_and_heading(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "other.md").write_text("# Other\n\n## A section\n")
    page.write_text(
        "[ok](other.md#a-section) [gone](missing.md) [bad](other.md#nowhere)\n"
        "```\n[in code](ignored.md)\n```\n`[in a span](ignored.md)` "
        "[web](https://example.org/x.md) [here](#local)\n"
    )
    targets = build_api.relative_links(page.read_text())
    assert targets == ["other.md#a-section", "missing.md", "other.md#nowhere"]
    assert build_api.broken_links([page]) == [
        f"{page}: missing.md (no such file)",
        f"{page}: other.md#nowhere (no heading)",
    ]
    assert build_api.github_anchors("# A `b` (c)/d\n## A `b` (c)/d\n") == {
        "a-b-cd",
        "a-b-cd-1",
    }


@pytest.mark.parametrize("path", [README, *PAGES, *RESULTS], ids=_name)
def test_no_heading_is_named_after_an_issue_number(path):
    named = [
        h
        for h in build_api.headings(path.read_text())
        if re.search(r"(?i)issue\s*\d", h)
    ]
    assert not named, f"{_name(path)}: {named}"
