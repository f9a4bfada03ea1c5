"""The README is a front page and docs/ the reference: every Python block of README.md and
docs/*.md runs as written (from the repository root), the README stays short and links every
docs page, and every relative link of those pages (and of the other READMEs) resolves, to a
file and, with a #fragment, to a heading or an explicit anchor of that file."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
# the other READMEs, whose links (to the README's or docs' sections among others) must resolve
OTHER_READMES = [ROOT / "sample_logs" / "README.md", ROOT / "reports" / "README.md"]
MAX_README_LINES = 200


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


BLOCKS = [
    (f"{_rel(page)}-{i}", block)
    for page in PAGES
    for i, block in enumerate(re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S))
]


def test_the_pages_have_python_blocks() -> None:
    assert len(BLOCKS) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("block", [b for _, b in BLOCKS], ids=[name for name, _ in BLOCKS])
def test_readme_block_runs(block: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    namespace: dict[str, object] = {"__name__": "readme"}
    exec(compile(block, "README.md", "exec"), namespace)  # an exception fails the test


def test_the_readme_is_a_front_page() -> None:
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines"


def test_the_readme_keeps_its_commands() -> None:
    """The one-line set-up and the test command that CI (.ci/run) runs, as the README gives them."""
    text = README.read_text()
    setup = (
        "    python3 -m venv .venv && .venv/bin/pip install -e '.[dev]' && "
        ".venv/bin/camplat-ident compile && .venv/bin/camplat-ident analyze "
        "sample_logs/paper_2c_4c.mcap --out reports/paper_2c_4c\n"
    )
    assert setup in text
    assert "    .venv/bin/python -m pytest\n" in text
    assert ".venv/bin/python -m pytest" in (ROOT / ".ci" / "run").read_text()


def test_the_docs_exist() -> None:
    names = {page.name for page in DOCS}
    for required in (
        "analyze.md",
        "estimators.md",
        "accuracy.md",
        "speed.md",
        "formats.md",
        "python.md",
        "layout.md",
    ):
        assert required in names
    assert "## Recommended bounds\n" in (ROOT / "docs" / "estimators.md").read_text()


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code (whose brackets are not links)."""
    text = re.sub(r"^( {0,3})(```|~~~).*?^\1\2[^\n]*$", "", text, flags=re.S | re.M)
    text = re.sub(r"^(?: {4}|\t).*$", "", text, flags=re.M)  # indented code blocks
    return re.sub(r"`[^`\n]*`", "", text)


LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def _links(page: Path) -> list[str]:
    return LINK.findall(_prose(page.read_text()))


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"`", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    text = page.read_text()
    prose = re.sub(r"^( {0,3})(```|~~~).*?^\1\2[^\n]*$", "", text, flags=re.S | re.M)
    anchors: set[str] = set()
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", prose, flags=re.M):
        slug, n = _slug(heading), 1
        base = slug
        while slug in anchors:
            slug, n = f"{base}-{n}", n + 1
        anchors.add(slug)
    anchors.update(re.findall(r"<a\s+(?:id|name)=\"([^\"]+)\"", text))
    return anchors


def test_every_docs_page_is_linked_from_the_readme() -> None:
    linked = {(README.parent / link.split("#")[0]).resolve() for link in _links(README)}
    missing = [_rel(page) for page in DOCS if page.resolve() not in linked]
    assert not missing, f"README.md does not link {missing}"


@pytest.mark.parametrize("page", PAGES + OTHER_READMES, ids=_rel)
def test_relative_links_resolve(page: Path) -> None:
    broken = []
    for link in _links(page):
        if re.match(r"[a-z][a-z0-9+.-]*:", link, flags=re.I):  # http:, https:, mailto:
            continue
        path, _, fragment = link.partition("#")
        target = (page.parent / path).resolve() if path else page.resolve()
        if not target.exists() or (
            fragment and target.suffix == ".md" and fragment not in _anchors(target)
        ):
            broken.append(link)
    assert not broken, f"{_rel(page)}: broken links {broken}"


def test_the_link_check_sees_links_and_anchors() -> None:
    """The checks above are not vacuous: the README links pages and sections, and the slugs are
    GitHub's."""
    assert len(_links(README)) >= len(DOCS)
    assert any("#" in link for link in _links(README))
    assert _slug("Many logs: `--jobs`, `--scheduler`, fsspec URLs") == (
        "many-logs---jobs---scheduler-fsspec-urls"
    )
    assert _slug("The current's timing") == "the-currents-timing"
