"""The documentation a newcomer reads: a short README that leads to pages by need, links that resolve."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = ("topics", "bags", "heads", "teachers", "benchmarks", "architecture")
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_readme_is_at_most_8_kb_and_has_the_two_commands_and_deployment_first():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 8192
    assert "make demo" in text and "make test" in text
    deploy = text.index("ros2 run vkd_policy head_node")
    for internal in ("C kernel", "AVX", "as_strided", "chunk index"):  # internals live in docs/
        assert internal not in text[:deploy], internal


@pytest.mark.parametrize("page", PAGES)
def test_every_docs_page_exists_and_the_readme_links_it(page):
    assert (ROOT / "docs" / f"{page}.md").is_file()
    assert f"docs/{page}.md" in (ROOT / "README.md").read_text()


def relative_links(path: Path) -> list[str]:
    return [m for m in LINK.findall(path.read_text()) if not re.match(r"[a-z]+:", m)]


def test_every_relative_link_in_readme_and_docs_resolves(tmp_path):
    bad = tmp_path / "bad.md"
    bad.write_text("[x](nope.md) [y](https://example.org) [z](bad.md#top)")
    assert relative_links(bad) == ["nope.md", "bad.md"]  # the checker sees what it must
    broken = [f"{md.relative_to(ROOT)} -> {link}" for md in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
              for link in relative_links(md) if not (md.parent / link).exists()]
    assert broken == []
