"""The README's worked loop is the output of docs/worked_loop.py: its numbers cannot drift."""

from __future__ import annotations

import runpy
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_readme_shows_what_the_worked_loop_prints():
    loop = runpy.run_path(str(ROOT / "docs" / "worked_loop.py"))["worked_loop"]()
    readme = (ROOT / "README.md").read_text()
    begin, end = "<!-- worked-loop:begin -->\n", "\n<!-- worked-loop:end -->"
    shown = readme[readme.index(begin) + len(begin):readme.index(end)]
    assert shown == loop


def test_the_readme_shows_what_the_post_example_prints():
    block = runpy.run_path(str(ROOT / "docs" / "worked_loop.py"))["post_example"]()
    readme = (ROOT / "README.md").read_text()
    begin, end = "<!-- post-example:begin -->\n", "\n<!-- post-example:end -->"
    assert readme[readme.index(begin) + len(begin):readme.index(end)] == block
