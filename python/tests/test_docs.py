"""The documentation's links hold: every relative link and image of README.md, python/README.md,
docs/*.md and benches/README.md names a file of the repository, and every #anchor a heading of
its page (GitHub's slugs); the README keeps the two commands (`.ci/run` runs its test command)
and its pictures are small."""

from __future__ import annotations

import glob
import os
import re
from typing import List, Set

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PAGES = sorted({os.path.join(REPO, p) for p in ("README.md", "python/README.md", "benches/README.md")}
               | set(glob.glob(os.path.join(REPO, "docs", "*.md"))))
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
IMG = re.compile(r"<img\s[^>]*src=\"([^\"]+)\"")


def _text_outside_code(path: str) -> str:
    out, fence = [], False
    for line in open(path, encoding="utf-8"):
        if line.lstrip().startswith("```"):
            fence = not fence
            continue
        if not fence:
            out.append(re.sub(r"`[^`]*`", "", line))   # inline code is not a link
    return "".join(out)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but '-' and '_' dropped, spaces as '-'."""
    s = re.sub(r"`", "", heading.strip().lower())
    s = "".join(c for c in s if c.isalnum() or c in " -_")
    return s.replace(" ", "-")


def anchors(path: str) -> Set[str]:
    seen: dict = {}
    out = set()
    fence = False
    for line in open(path, encoding="utf-8"):
        if line.lstrip().startswith("```"):
            fence = not fence
        if fence or not re.match(r"#{1,6} ", line):
            continue
        a = slug(line.lstrip("#"))
        n = seen.get(a, 0)
        seen[a] = n + 1
        out.add(a if n == 0 else f"{a}-{n}")
    return out


def links(path: str) -> List[str]:
    text = _text_outside_code(path)
    return LINK.findall(text) + IMG.findall(text)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: os.path.relpath(p, REPO))
def test_links_resolve(page):
    bad = []
    for target in links(page):
        if re.match(r"[a-z]+:", target):        # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = os.path.normpath(os.path.join(os.path.dirname(page), file)) if file else page
        if not os.path.exists(dest):
            bad.append(f"{target}: no {os.path.relpath(dest, REPO)}")
        elif anchor and dest.endswith(".md") and anchor not in anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {os.path.relpath(dest, REPO)}")
    assert not bad, f"{os.path.relpath(page, REPO)}:\n" + "\n".join(bad)


def test_slug_is_githubs():
    assert slug("The recorder, measured (this machine: 2 cores, Debian 12)") == \
        "the-recorder-measured-this-machine-2-cores-debian-12"
    assert slug("BAKU's own code: the adapter (`baku_repo`)") == "bakus-own-code-the-adapter-baku_repo"


def test_readme_keeps_the_two_commands_and_small_pictures():
    text = open(os.path.join(REPO, "README.md"), encoding="utf-8").read()
    block = re.search(r"```sh\n(.*?)```", text, re.S).group(1)
    assert [line.split()[0] for line in block.strip().splitlines()] == ["scripts/demo", "scripts/test"]
    assert "exec scripts/test" in open(os.path.join(REPO, ".ci", "run"), encoding="utf-8").read()
    pics = [t for t in links(os.path.join(REPO, "README.md")) if t.startswith("assets/")]
    assert len(pics) >= 3
    for p in pics:
        size = os.path.getsize(os.path.join(REPO, p))
        assert 1000 < size < 300_000, (p, size)
