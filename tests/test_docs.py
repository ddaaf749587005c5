"""Every ```python block of README.md and docs/*.md runs: a NameError in a page fails CI.

The blocks of one page run in order in one namespace, in a fresh temporary working directory
(so examples that write files leave the checkout clean). A block opts out only with the marker
comment ``# docs-test: skip`` followed by the reason (for a snippet that needs files a shell
command makes); keep those rare.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)
SKIP = "# docs-test: skip"


def python_blocks(page: Path) -> list[tuple[int, str]]:
    """(first line number, code) of each ```python block of ``page``."""
    text = page.read_text(encoding="utf-8")
    return [(text.count("\n", 0, m.start(1)) + 1, m.group(1)) for m in BLOCK.finditer(text)]


def test_blocks_are_found():
    """The extractor is not vacuous: docs/api.md has blocks and each has code."""
    blocks = python_blocks(ROOT / "docs" / "api.md")
    assert len(blocks) >= 3 and all(code.strip() for _, code in blocks)


def test_skip_markers_give_a_reason():
    for page in PAGES:
        for line, code in python_blocks(page):
            for text in code.splitlines():
                if text.strip().startswith(SKIP):
                    reason = text.strip()[len(SKIP) :].strip(" :-—")
                    assert len(reason) > 10, f"{page.name}:{line}: '{SKIP}' needs a reason"


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)], ids=lambda p: p.name)
def test_page_examples_run(page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    for line, code in python_blocks(page):
        if SKIP in code:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                exec(compile(code, f"{page.relative_to(ROOT)}:{line}", "exec"), namespace)
            except Exception as exc:  # name the page and the block's line
                raise AssertionError(
                    f"{page.relative_to(ROOT)}, block at line {line}: {type(exc).__name__}: {exc}"
                ) from exc
    assert os.getcwd() == str(tmp_path)


def test_conventions_are_cited_from_the_repository():
    """The project's conventions live in docs/conventions.md; nothing cites a file outside the repo."""
    outside = "shared/" + "CONVENTIONS"  # split so this file does not match itself
    hits = [
        f"{path.relative_to(ROOT)}"
        for top in ("halfcar_opt", "derive", "tests", "docs", "benchmarks")
        for path in (ROOT / top).rglob("*")
        if path.is_file()
        and path.suffix in (".py", ".md", ".toml", ".in")
        and outside in path.read_text(encoding="utf-8", errors="ignore")
    ]
    hits += ["README.md"] if outside in (ROOT / "README.md").read_text(encoding="utf-8") else []
    assert hits == []
    text = (ROOT / "docs" / "conventions.md").read_text(encoding="utf-8")
    for word in (
        "free_play",
        "`other`",
        "verdict.effects",
        "compression positive",
        "body_acc",
        "median of at least five",
    ):
        assert word in text, word
