"""The documentation: README.md stays short, every relative link in README.md and docs/ resolves,
and the README's quickstart is two commands.

Pure text checks (standard library only, no JAX): fast enough to run alone,
``python -m pytest -q tests/test_docs.py -p no:xdist``.

Links checked: inline links and images ``[text](target)`` / ``![alt](target)`` and reference
definitions ``[label]: target``, outside fenced code blocks and inline code. Links with a scheme
(``http:``, ``https:``, ``mailto:``, ...) are not checked. A relative target must exist (a file or
a folder, relative to the Markdown file); a ``#anchor`` into a ``.md`` file (or a bare ``#anchor``
into the same file) must name one of its headings, by GitHub's slug rules: the heading's text
lowercased, characters other than letters, digits, spaces, ``-`` and ``_`` dropped, spaces turned
into ``-``, and ``-1``, ``-2``, ... appended to repeated slugs.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_README_LINES = 250
QUICKSTART_COMMANDS = ("bash scripts/main.sh", "bash scripts/test.sh")

FENCE = re.compile(r"^\s{0,3}(`{3,}|~{3,})")
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
INLINE_CODE = re.compile(r"(`+)(?:.+?)\1")
# [text](target) and ![alt](target); the text may hold one level of brackets (e.g. ``[`x[0]`]``)
INLINE_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*(<[^>]*>|[^)\s]*)(?:\s+[\"'(][^)]*)?\s*\)")
REFERENCE_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*(<[^>]*>|\S+)")
HTML_ANCHOR = re.compile(r"<a\s[^>]*\b(?:name|id)\s*=\s*[\"']([^\"']+)[\"']", re.IGNORECASE)
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def markdown_files() -> list[Path]:
    return [README] + sorted((ROOT / "docs").rglob("*.md"))


def rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def prose_lines(text: str):
    """``(line number, line)`` of the lines outside fenced code blocks, inline code removed."""
    fence = None
    for number, line in enumerate(text.splitlines(), 1):
        m = FENCE.match(line)
        if m:
            marker = m.group(1)
            if fence is None:
                fence = marker
            elif marker[0] == fence[0] and len(marker) >= len(fence) and not line.strip()[len(marker):].strip():
                fence = None
            continue
        if fence is None:
            yield number, INLINE_CODE.sub("", line)


def github_slug(heading: str) -> str:
    """GitHub's anchor for a heading's Markdown text."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links and images: their text
    text = re.sub(r"<[^>]+>", "", text)  # inline HTML tags
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)  # \w: letters, digits and '_'
    return text.replace(" ", "-")


def anchors(path: Path, cache: dict = {}) -> set[str]:  # noqa: B006 (a per-process cache)
    if path not in cache:
        seen: dict[str, int] = {}
        found = set()
        fence = None
        for line in path.read_text(encoding="utf-8").splitlines():
            m = FENCE.match(line)
            if m:
                fence = m.group(1) if fence is None else (None if m.group(1)[0] == fence[0] else fence)
                continue
            if fence is not None:
                continue
            found.update(HTML_ANCHOR.findall(line))
            h = HEADING.match(line)
            if h:
                slug = github_slug(h.group(2))
                n = seen.get(slug, 0)
                seen[slug] = n + 1
                found.add(slug if n == 0 else f"{slug}-{n}")
        cache[path] = found
    return cache[path]


def links(path: Path):
    """``(line number, target)`` of every link of a Markdown file."""
    for number, line in prose_lines(path.read_text(encoding="utf-8")):
        for m in INLINE_LINK.finditer(line):
            yield number, m.group(1)
        m = REFERENCE_DEF.match(line)
        if m:
            yield number, m.group(1)


def broken_link(source: Path, target: str) -> str | None:
    """Why the link ``target`` of ``source`` is broken, or None."""
    target = target.strip("<>").strip()
    if not target or SCHEME.match(target):
        return None
    file_part, _, anchor = target.partition("#")
    dest = (source.parent / unquote(file_part)).resolve() if file_part else source
    if file_part:
        try:
            dest.relative_to(ROOT)
        except ValueError:
            return "points outside the repository"
        if not dest.exists():
            return f"{rel(dest) if dest.is_relative_to(ROOT) else dest} does not exist"
    if anchor and dest.is_file() and dest.suffix.lower() == ".md":
        if unquote(anchor).lower() not in anchors(dest):
            return f"{rel(dest)} has no heading with the anchor #{anchor}"
    return None


def test_readme_is_at_most_250_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, (f"README.md has {n} lines, more than {MAX_README_LINES}: "
                                   "move the details into docs/")


def test_every_relative_link_resolves():
    files = markdown_files()
    assert len(files) > 1, "docs/ holds no Markdown file"
    broken = []
    for path in files:
        for number, target in links(path):
            why = broken_link(path, target)
            if why:
                broken.append(f"{rel(path)}:{number}: ({target}) {why}")
    assert not broken, f"{len(broken)} broken link(s):\n" + "\n".join(broken)


def test_readme_quickstart_is_two_commands():
    lines = README.read_text(encoding="utf-8").splitlines()
    start = next((i for i, line in enumerate(lines) if re.match(r"^##\s+Quickstart\b", line)), None)
    assert start is not None, "README.md has no '## Quickstart' section"
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"^#{1,2}\s", lines[i])), len(lines))
    section = lines[start + 1:end]
    blocks, block = [], None
    for line in section:
        if block is None:
            m = re.match(r"^\s{0,3}```\s*(\S*)", line)
            if m:
                block = (m.group(1), [])
        elif re.match(r"^\s{0,3}```\s*$", line):
            blocks.append(block)
            block = None
        else:
            block[1].append(line)
    assert block is None, "README.md: a code block of the Quickstart section is not closed"
    bash = [body for lang, body in blocks if lang in ("bash", "sh", "shell", "console")]
    assert len(bash) == 1, f"README.md: the Quickstart section has {len(bash)} bash blocks, expected one"
    commands, pending = [], ""
    for line in bash[0]:
        s = line.strip()
        if not s or (s.startswith("#") and not pending):
            continue
        pending += s[:-1].rstrip() + " " if s.endswith("\\") else s
        if not s.endswith("\\"):
            commands.append(pending.strip())
            pending = ""
    if pending:
        commands.append(pending.strip())
    assert len(commands) == 2, f"README.md: the Quickstart block has {len(commands)} commands, expected 2: {commands}"
    assert tuple(commands) == QUICKSTART_COMMANDS, (f"README.md: the Quickstart commands are {commands}, "
                                                    f"expected {list(QUICKSTART_COMMANDS)}")


def test_the_link_checker_finds_broken_links_and_anchors(tmp_path, monkeypatch):
    """The checker itself: a missing file, a missing heading and a good anchor."""
    T = sys.modules[__name__]
    root = tmp_path
    (root / "docs").mkdir()
    good = root / "docs" / "page.md"
    good.write_text("# A page\n\n## The closed loop (`experiments/closed_loop.py`)\n\n## Faster, plant's\n"
                    "## Faster, plant's\n")
    src = root / "README.md"
    src.write_text("x")
    monkeypatch.setattr(T, "ROOT", root)
    assert T.broken_link(src, "docs/page.md#the-closed-loop-experimentsclosed_looppy") is None
    assert T.broken_link(src, "docs/page.md#faster-plants-1") is None
    assert T.broken_link(src, "https://example.org/x") is None
    assert T.broken_link(src, "mailto:a@b.c") is None
    assert "does not exist" in T.broken_link(src, "docs/missing.md")
    assert "no heading" in T.broken_link(src, "docs/page.md#nothing-here")
    assert "outside" in T.broken_link(src, "../elsewhere.md")
    assert T.github_slug("Motor actuation with F/T noise") == "motor-actuation-with-ft-noise"
    assert T.github_slug("The QP-TSID (`wbc_jax.control.qp_tsid`)") == "the-qp-tsid-wbc_jaxcontrolqp_tsid"
    text = "a [x](one.md) `[y](code.md)` ![i](img.png \"t\")\n```\n[z](fenced.md)\n```\n[r]: ref.md\n"
    p = tmp_path / "t.md"
    p.write_text(text)
    assert [t for _, t in T.links(p)] == ["one.md", "img.png", "ref.md"]


@pytest.mark.slow
def test_readme_example_runs():
    """The README's Python example runs as written (from the project root), and its batched
    controller step gives finite torques for the 8 robots."""
    import subprocess

    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(encoding="utf-8"), re.S)
    assert len(blocks) == 1, f"expected one Python example in the README, found {len(blocks)}"
    check = ("\nimport numpy as _np\nassert tau.shape == (8, robot.n_joints) and _np.all(_np.isfinite(tau))\n"
             "assert _np.all(_np.asarray(log.tsid_ok))\n"
             "assert M.shape == (robot.nv, robot.nv) and est.wrenches.shape == (2, 6)\nprint('README example ok')\n")
    r = subprocess.run([sys.executable, "-c", blocks[0] + check], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "README example ok" in r.stdout
