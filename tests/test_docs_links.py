"""Every relative link in README.md and the markdown under docs/ and experiments/ names a file that exists.

Links inside fenced code blocks and inline code are not links; web addresses and in-page anchors are not
checked. A target's ``#anchor`` is dropped before the file is looked up.
"""

from __future__ import annotations

import glob
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE_CODE = re.compile(r"`[^`]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*(<[^>]*>|[^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")
_EXTERNAL = ("http://", "https://", "mailto:", "ftp://")


def markdown_files(root: str = ROOT) -> list[str]:
    files = [os.path.join(root, "README.md")]
    for pattern in ("docs/**/*.md", "experiments/**/*.md"):
        files += glob.glob(os.path.join(root, pattern), recursive=True)
    return sorted(f for f in files if os.path.isfile(f))


def links(path: str):
    """(line number, target) of every inline link or image outside code."""
    fenced = False
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if _FENCE.match(line):
                fenced = not fenced
                continue
            if fenced:
                continue
            for match in _LINK.finditer(_INLINE_CODE.sub("", line)):
                yield number, match.group(1).strip("<>")


def broken_links(path: str) -> list[str]:
    wrong = []
    for number, target in links(path):
        if target.startswith(_EXTERNAL) or target.startswith("#"):
            continue
        file_part = target.split("#", 1)[0]
        resolved = os.path.normpath(os.path.join(os.path.dirname(path), file_part))
        if not os.path.exists(resolved):
            wrong.append(f"{os.path.relpath(path, ROOT)}:{number}: {target}")
    return wrong


def test_every_relative_link_resolves():
    files = markdown_files()
    assert os.path.join(ROOT, "README.md") in files and len(files) > 5, files
    wrong = [entry for path in files for entry in broken_links(path)]
    assert not wrong, "broken links:\n" + "\n".join(wrong)


def test_the_check_finds_a_broken_link(tmp_path):
    (tmp_path / "there.md").write_text("x")
    page = tmp_path / "page.md"
    page.write_text("[ok](there.md) [ok too](there.md#part) [web](https://example.org) [anchor](#top)\n"
                    "`[code](missing_in_code.md)`\n```\n[fenced](missing_in_fence.md)\n```\n"
                    "[gone](missing.md) ![image](img/missing.png \"title\")\n")
    assert [line.split(": ", 1)[1] for line in broken_links(str(page))] == ["missing.md", "img/missing.png"]
