"""The README and the docs pages hold together: every relative link reaches a file, every
#anchor a heading of its page, and the README stays short enough to read to the end.

No Markdown parser is installed in the venv (and requirements are pinned), so links and
headings are read with the two regular expressions GitHub's rendering needs here: inline
links `[text](target)` outside fenced blocks, and ATX headings `#`..`######`, with
GitHub's anchor rule (lower case; drop what is not a letter, digit, space, `-` or `_`;
spaces to `-`; a repeated heading gets `-1`, `-2`, ...).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import REPO

PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
LINK = re.compile(r"\[(?:[^\[\]]|\[[^\]]*\])*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
README_MAX_LINES = 300


def prose_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks."""
    out, fenced = [], False
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            out.append((number, line))
    return out


def anchors(path: Path) -> set[str]:
    """The anchors GitHub gives the page's headings."""
    seen: dict[str, int] = {}
    result = set()
    for _, line in prose_lines(path):
        match = HEADING.match(line)
        if not match:
            continue
        slug = re.sub(r"[^\w\- ]", "", match.group(2).lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        result.add(slug if count == 0 else f"{slug}-{count}")
    return result


def links(path: Path) -> list[tuple[int, str]]:
    return [(number, target) for number, line in prose_lines(path) for target in LINK.findall(line)]


def test_the_pages_exist():
    names = {p.name for p in PAGES}
    for page in ("walkthrough.md", "spec.md", "executables.md", "datasets-and-checkpoints.md", "algorithms.md",
                 "benchmarks.md", "ros2-without-ros.md", "cameras.md", "interop.md", "recovery.md"):
        assert page in names, page


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(page):
    broken = []
    for number, target in links(page):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:: not checked (no network here)
            continue
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            broken.append(f"{page.name}:{number}: {target}: no such file")
        elif not dest.resolve().is_relative_to(REPO):
            broken.append(f"{page.name}:{number}: {target}: outside the repository")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{page.name}:{number}: {target}: no heading #{anchor} in {dest.name}")
    assert not broken, "\n".join(broken)


def test_the_readme_links_every_docs_page():
    linked = {(REPO / target.partition("#")[0]).resolve() for _, target in links(REPO / "README.md")}
    unlinked = [p.name for p in PAGES[1:] if p.resolve() not in linked]
    assert not unlinked, f"README.md does not link: {unlinked}"


def test_the_readme_is_short():
    lines = len((REPO / "README.md").read_text().splitlines())
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines; reference belongs on a docs/ page"


def test_the_anchor_rule_and_the_link_reader():
    """The two readers on a page of known headings and links (a typo in either would pass every page)."""
    page = REPO / "docs" / "spec.md"
    assert {"the-task-spec", "cameras-image", "frames-tf"} <= anchors(page)
    assert "docs/walkthrough.md" in [target for _, target in links(REPO / "README.md")]
    assert LINK.findall("see [`rank`](executables.md#rank) and [a [b] c](x.md)") == ["executables.md#rank", "x.md"]
