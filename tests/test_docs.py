"""The documentation runs as written and cites what exists.

Every fenced ```python block of README.md and docs/*.md is executed. The blocks of one file run in
order in one namespace (a later block may use what an earlier one defined, as a reader would), in
a temporary working directory. A block may be excluded only by an HTML comment on the line just
before its fence that gives the reason, ``<!-- docs-test: skip (why it cannot run here) -->``.
Other fences (bash, text) are not executed.

Also checked: the ``docs/*.md`` files and ``"section"`` names that docstrings and comments cite
exist, relative links in the docs resolve, the docs name no machine paths, and the sdist carries
every doc the README links.
"""

from __future__ import annotations

import fnmatch
import gc
import json
import re
import tempfile
import textwrap
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]

_FENCE = re.compile(r"^(\s*)(`{3,}|~{3,})\s*([\w+-]*)[^\n]*$")
_SKIP = re.compile(r"<!--\s*docs-test:\s*skip\s*\((?P<why>[^)]+)\)\s*-->")


@dataclass(frozen=True)
class Block:
    """One fenced code block: its language, its first code line (1-based) and its dedented text."""

    lang: str
    line: int
    code: str
    skip_reason: str | None


def code_blocks(text: str) -> list[Block]:
    """Fenced code blocks of a Markdown text, in order (indented fences in lists included)."""
    lines = text.splitlines()
    blocks: list[Block] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence, lang = m.groups()
        prev = lines[i - 1] if i > 0 else ""
        skip = _SKIP.search(prev)
        body: list[str] = []
        j = i + 1
        while j < len(lines) and not (
            lines[j].strip().startswith(fence[0] * len(fence)) and lines[j].strip().strip(fence[0]) == ""
        ):
            body.append(lines[j][len(indent) :] if lines[j].startswith(indent) else lines[j])
            j += 1
        if j == len(lines):
            raise ValueError(f"unclosed code fence opened on line {i + 1}")
        blocks.append(
            Block(lang.lower(), i + 2, textwrap.dedent("\n".join(body)) + "\n", skip.group("why") if skip else None)
        )
        i = j + 1
    return blocks


def python_blocks(path: Path) -> list[Block]:
    return [b for b in code_blocks(path.read_text(encoding="utf-8")) if b.lang in ("python", "py", "python3")]


def test_block_extraction_by_hand():
    text = (
        "intro\n```bash\necho no\n```\n"
        "```python\nx = 1\n```\n"
        "- a list item:\n\n  ```python\n  if x:\n      y = 2\n  ```\n"
        "<!-- docs-test: skip (needs a GPU) -->\n```python\nraise SystemExit\n```\n"
    )
    blocks = code_blocks(text)
    assert [(b.lang, b.line) for b in blocks] == [("bash", 3), ("python", 6), ("python", 11), ("python", 16)]
    assert blocks[1].code == "x = 1\n"
    assert blocks[2].code == "if x:\n    y = 2\n"
    assert blocks[3].skip_reason == "needs a GPU" and blocks[1].skip_reason is None
    with pytest.raises(ValueError, match="unclosed"):
        code_blocks("```python\nx = 1\n")


def test_readme_has_runnable_python():
    # guards the extractor: the README's usage example must be found (and so executed below)
    blocks = python_blocks(REPO / "README.md")
    assert blocks and all(b.skip_reason is None for b in blocks)
    assert any("multi_channel_volume(" in b.code for b in blocks)


@pytest.mark.parametrize("path", [p for p in DOCS if python_blocks(p)], ids=lambda p: str(p.relative_to(REPO)))
def test_python_blocks_run(path: Path, tmp_path, monkeypatch):
    blocks = python_blocks(path)
    monkeypatch.chdir(tmp_path)
    # the blocks' temporary files go here, so what a block leaves behind shows (checked below)
    scratch = tmp_path / "tempdir"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    namespace: dict = {"__name__": "__docs__"}
    ran = 0
    for block in blocks:
        if block.skip_reason is not None:
            continue
        # padded so that tracebacks give the line numbers of the Markdown file itself
        code = "\n" * (block.line - 1) + block.code
        exec(compile(code, str(path.relative_to(REPO)), "exec"), namespace)  # noqa: S102 - the point of the test
        ran += 1
    # a file whose every python block is marked skip would otherwise execute nothing and pass
    assert ran > 0, f"{path.name}: all {len(blocks)} python blocks are skipped, none ran"
    namespace.clear()  # what the blocks hold is released (an ONNX session's folder goes with it)
    gc.collect()
    left = sorted(p.name for p in scratch.iterdir())
    assert not left, f"{path.name}: its python blocks leave temporary files behind: {left}"


# --- what the code cites ----------------------------------------------------------------------------
_CITE = re.compile(r"docs/([\w-]+\.md)(?:\W{0,3}\"([^\"\n]+)\")?")


def _citations():
    out = []
    for root in ("python", "tests", "benchmarks", "crates"):
        for f in sorted((REPO / root).rglob("*")):
            if f.suffix not in (".py", ".pyi", ".rs") or f == Path(__file__).resolve():
                continue
            for m in _CITE.finditer(f.read_text(encoding="utf-8")):
                out.append((f.relative_to(REPO), m.group(1), m.group(2)))
    return out


def _headings(path: Path) -> list[str]:
    return [
        ln.lstrip("#").strip().lower() for ln in path.read_text(encoding="utf-8").splitlines() if ln.startswith("#")
    ]


def test_cited_docs_and_sections_exist():
    cites = _citations()
    assert len(cites) > 10  # the code does cite its docs; an empty scan would prove nothing
    missing = []
    for src, doc, section in cites:
        target = REPO / "docs" / doc
        if not target.is_file():
            missing.append(f"{src}: docs/{doc} does not exist")
        elif section and not any(section.lower() in h for h in _headings(target)):
            missing.append(f'{src}: docs/{doc} has no section "{section}"')
    assert not missing, "\n".join(missing)


_LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_links_resolve_and_no_machine_paths(path: Path):
    text = path.read_text(encoding="utf-8")
    for target in _LINK.findall(text):
        if "://" in target:
            continue
        assert (path.parent / target).exists(), f"{path.name}: link to {target} does not resolve"
    machine = re.findall(r"(?<![\w.~-])/(?:work|tmp|root|home|Users|mnt)/\S*", text)
    assert not machine, f"{path.name} names machine paths: {machine}"


def test_sdist_carries_the_docs_the_readme_links():
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    patterns = [
        item["path"] if isinstance(item, dict) else item
        for item in config["tool"]["maturin"].get("include", [])
        if not isinstance(item, dict) or item.get("format", "sdist") == "sdist"
    ]
    linked = {t for t in _LINK.findall((REPO / "README.md").read_text(encoding="utf-8")) if "://" not in t}
    assert "LICENSE" in linked and any(t.startswith("docs/") for t in linked)
    for target in sorted(linked):
        assert any(fnmatch.fnmatch(target, p) for p in patterns), f"sdist include lacks {target}"


# --- the tables of docs/conventions.md against deepfuse.skeleton ----------------------------------
def _table_after(heading: str, path: Path = REPO / "docs" / "conventions.md") -> list[list[str]]:
    """Rows (cells stripped, header and rule dropped) of the first Markdown table under ``heading``."""
    lines = path.read_text(encoding="utf-8").splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("#") and ln.lstrip("#").strip() == heading)
    rows = []
    for ln in lines[start + 1 :]:
        if ln.startswith("#"):
            break
        if ln.startswith("|"):
            rows.append([c.strip().strip("`") for c in ln.strip().strip("|").split("|")])
        elif rows:
            break
    return rows[2:]


def test_conventions_tables_match_the_skeleton_module():
    from deepfuse import skeleton as S

    joints = _table_after("Joints")
    assert [int(r[0]) for r in joints] == list(range(len(S.TC_JOINTS)))
    assert [r[1] for r in joints] == list(S.TC_JOINTS)
    assert [r[2] for r in joints] == [S.TC_JOINTS[p] if p >= 0 else "(root)" for p in S.TC_PARENTS]

    imus = _table_after("IMUs")
    assert [r[1] for r in imus] == list(S.IMU_NAMES)
    assert [r[2] for r in imus] == [S.TC_JOINTS[j] for j in S.IMU_JOINT]
    assert [r[3] for r in imus] == [S.TC_JOINTS[j] for j in S.IMU_BONE_START]
    ends = ["(head top)" if n == "Head" else "(toe)" for n in S.IMU_NAMES]
    assert [r[4] for r in imus] == [S.TC_JOINTS[j] if j >= 0 else ends[b] for b, j in enumerate(S.IMU_BONE_END)]
    table = [[float(x) for x in r[5].strip("()").split(",")] for r in imus]
    assert table == S.IMU_BONE_DIRECTION.tolist()

    text = (REPO / "docs" / "conventions.md").read_text(encoding="utf-8")
    for name in ("TC_EVAL16", "H36M_17", "H36M_14"):
        listed = re.search(rf"`{name}`\)?[^`\[]*`(\[[\d, ]+\])`", text)
        assert listed, f"docs/conventions.md does not list {name}"
        assert json.loads(listed.group(1)) == list(getattr(S, name)), name
