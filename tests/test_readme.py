"""The Python examples of README.md and docs/*.md run as written (from the repository root), and their links resolve.

Every fenced block opened with ```python is executed in a fresh namespace with the repository root as the
working directory; an exception fails the test, and so does a DeprecationWarning of ``cbr``'s moved names (the
pages show the current import paths). A block that cannot run standalone (it needs a running session, a meshcat
server, or data it names without defining) is opened with ```python no-run: it is compiled, not run. A block
followed directly by an ```output block must print exactly that text. Any other word after ```python is an
error, so a misspelt marker cannot silence a block.

Relative links (``[text](docs/x.md#anchor)``) must name an existing file and, with an anchor, a heading of that
Markdown file (GitHub's anchors: lowercase, punctuation dropped, spaces as hyphens).
"""

import contextlib
import io
import os
import re
import warnings

import pytest

ROOT = os.path.normpath(os.path.join(os.path.dirname(__file__), ".."))
PAGES = ["README.md"] + sorted(
    os.path.join("docs", f) for f in os.listdir(os.path.join(ROOT, "docs")) if f.endswith(".md"))
MARKERS = ("", "no-run")

FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.M | re.S)
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def _read(page):
    with open(os.path.join(ROOT, page), encoding="utf-8") as fh:
        return fh.read()


def _blocks():
    """(page, line, marker, code, expected output or None) of every ```python block."""
    out = []
    for page in PAGES:
        text = _read(page)
        fences = list(FENCE.finditer(text))
        for i, m in enumerate(fences):
            info = m.group(1).strip().split()
            if not info or info[0] != "python":
                continue
            expected = None
            nxt = fences[i + 1] if i + 1 < len(fences) else None
            if nxt is not None and nxt.group(1).strip() == "output" and not text[m.end():nxt.start()].strip():
                expected = nxt.group(2)
            line = text.count("\n", 0, m.start()) + 1
            out.append((page, line, " ".join(info[1:]), m.group(2), expected))
    return out


BLOCKS = _blocks()


def test_pages_have_examples():
    pages = {b[0] for b in BLOCKS}
    assert "README.md" in pages
    assert len(pages) >= 5, pages
    assert sum(1 for b in BLOCKS if b[2] == "") >= 7


@pytest.mark.parametrize("page, line, marker, code, expected", BLOCKS, ids=[f"{b[0]}:{b[1]}" for b in BLOCKS])
def test_example_runs(page, line, marker, code, expected, monkeypatch):
    assert marker in MARKERS, f"{page}:{line}: unknown marker ```python {marker} (known: {MARKERS})"
    compiled = compile(code, f"{page} python block at line {line}", "exec")
    if marker == "no-run":
        assert expected is None, f"{page}:{line}: a no-run block cannot promise an output"
        return
    monkeypatch.chdir(ROOT)
    buf = io.StringIO()
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=r"cbr\.\w+ is deprecated", category=DeprecationWarning)
        with contextlib.redirect_stdout(buf):
            exec(compiled, {"__name__": "__readme__"})
    if expected is not None:
        got = [s.rstrip() for s in buf.getvalue().rstrip("\n").split("\n")]
        want = [s.rstrip() for s in expected.rstrip("\n").split("\n")]
        assert got == want, f"{page}:{line}: the block printed\n" + "\n".join(got)


def _slug(heading):
    s = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return s.replace(" ", "-")


def _anchors(page):
    text = FENCE.sub("", _read(page))
    slugs, seen = set(), {}
    for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M):
        s = _slug(m.group(1))
        n = seen.get(s, 0)
        slugs.add(s if n == 0 else f"{s}-{n}")
        seen[s] = n + 1
    return slugs


def _links():
    out = []
    for page in PAGES:
        text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), _read(page))
        for m in LINK.finditer(text):
            target = m.group(1) or m.group(2)
            if re.match(r"[a-z]+:", target):
                continue
            out.append((page, text.count("\n", 0, m.start()) + 1, target))
    return out


LINKS = _links()


def test_pages_have_links():
    assert len(LINKS) >= 20


@pytest.mark.parametrize("page, line, target", LINKS, ids=[f"{p}:{n}:{t}" for p, n, t in LINKS])
def test_link_resolves(page, line, target):
    path, _, anchor = target.partition("#")
    dest = os.path.normpath(os.path.join(ROOT, os.path.dirname(page), path)) if path else os.path.join(ROOT, page)
    assert os.path.exists(dest), f"{page}:{line}: {target}: no such file"
    if anchor and dest.endswith(".md"):
        rel = os.path.relpath(dest, ROOT)
        assert anchor in _anchors(rel), f"{page}:{line}: {target}: no heading with that anchor in {rel}"
