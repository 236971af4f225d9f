"""Every relative link of the project's markdown resolves: the file exists and, for ``#anchor``, the heading does.

Anchors follow GitHub's rule for headings (lower case, punctuation other than ``-`` and ``_`` dropped, spaces to
``-``, a repeated heading gets ``-1``, ``-2``, ...). Links into ``docs/tried/post_processing.md`` are allowed
while that page is still missing, since it is written together with the estimator's refactor.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^\s*(```|~~~)")
PENDING = {ROOT / "docs" / "tried" / "post_processing.md"}


def markdown_files() -> list[Path]:
    """The markdown of the repository: README, CHANGELOG and docs/ (not the data or environment folders)."""
    files = [p for p in (ROOT / "README.md", ROOT / "CHANGELOG.md") if p.is_file()]
    return files + sorted((ROOT / "docs").rglob("*.md"))


def _text_lines(path: Path) -> list[str]:
    """The lines of a markdown file outside fenced code blocks."""
    out, fenced = [], False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return out


def slug(heading: str) -> str:
    """GitHub's anchor of a heading text."""
    text = re.sub(r"`|\*\*|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor the headings of a markdown file define."""
    seen: dict[str, int] = {}
    out = set()
    for line in _text_lines(path):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def relative_links(path: Path) -> list[str]:
    """The relative link targets of a markdown file (no URLs, no mail links), outside code blocks and spans."""
    targets = []
    for line in _text_lines(path):
        line = re.sub(r"`[^`]*`", "", line)
        for m in LINK.finditer(line):
            target = m.group(1) or m.group(2)
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):
                continue
            targets.append(target)
    return targets


def broken_links(path: Path) -> list[str]:
    """``target: reason`` for each link of ``path`` that does not resolve."""
    bad = []
    for target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if dest in PENDING:
            continue
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target}: no heading with anchor #{anchor}")
    return bad


def test_slug_follows_github() -> None:
    assert slug("7. Installation for GPU users") == "7-installation-for-gpu-users"
    assert slug("Real pairs: `ycbv_real`") == "real-pairs-ycbv_real"
    assert slug("Twice the training views (2026-12-17), tried, not kept") == (
        "twice-the-training-views-2026-12-17-tried-not-kept"
    )


def test_broken_links_are_found(tmp_path: Path) -> None:
    (tmp_path / "a.md").write_text("# Top\n\n[ok](#top) [bad](#nowhere) [gone](b.md)\n```\n[code](c.md)\n```\n")
    assert broken_links(tmp_path / "a.md") == ["#nowhere: no heading with anchor #nowhere", "b.md: no such file"]


@pytest.mark.parametrize("path", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(path: Path) -> None:
    assert broken_links(path) == []
