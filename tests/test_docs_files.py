"""Every file the README and the docs point to is in the repository."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# markdown links and images, and backticked repository paths such as `docs/hil.md`
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")
PATH = re.compile(r"`((?:docs|benchmarks|hil/scenarios|guidectl/rig/profiles)/[\w./-]+)`")


def _targets(doc: Path) -> list[str]:
    text = doc.read_text()
    found = LINK.findall(text) + PATH.findall(text)
    return [t for t in found if not re.match(r"[a-z]+://", t)]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_linked_files_exist(doc: Path) -> None:
    missing = [
        t for t in _targets(doc) if not (doc.parent / t).exists() and not (ROOT / t).exists()
    ]
    assert not missing, f"{doc.name} points to files that are not in the repository: {missing}"


def test_the_readme_shows_its_figures() -> None:
    assert any(t.endswith(".png") for t in _targets(ROOT / "README.md"))
