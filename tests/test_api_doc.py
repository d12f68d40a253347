"""The API reference page is what scripts/api_doc.py writes from the package, and the package's
``__all__`` lists hold only real, documented names.

The generator's helpers are checked on hand-made modules and values first (so that a page that
matches the generator is known to say the right things), then the page itself against a fresh
run, then every public module's ``__all__``.
"""

from __future__ import annotations

import ast
import collections
import dataclasses
import difflib
import importlib
import importlib.util
import io
import sys
import textwrap
import types
from contextlib import redirect_stdout
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "api.md"
REGENERATE = ".venv/bin/python scripts/api_doc.py > docs/api.md"


def _load_generator() -> types.ModuleType:
    spec = importlib.util.spec_from_file_location("api_doc", REPO / "scripts" / "api_doc.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["api_doc"] = mod  # dataclasses look their module up by name
    spec.loader.exec_module(mod)
    return mod


api_doc = _load_generator()


@pytest.fixture(scope="module")
def sections():
    return api_doc.sections()


# --- the helpers, on hand-made cases ---------------------------------------------------------------
def test_constant_docs_found_as_written(tmp_path, monkeypatch):
    (tmp_path / "apidoc_case_src.py").write_text(
        textwrap.dedent(
            '''
            """A module."""
            # --- a section comment, not a docstring
            #: Above, first line;
            #: second line.
            ABOVE = 1
            TRAILING = 2  #: on the same line
            BELOW = 3
            """A string just below."""
            LOW, HIGH = 4, 5  #: a pair
            # a plain comment
            NONE = 6
            if True:
                #: inside an if
                GUARDED = 7
            '''
        ),
        encoding="utf-8",
    )
    (tmp_path / "apidoc_case_reexport.py").write_text(
        "from apidoc_case_src import ABOVE as RENAMED, NONE\nLOCAL = 8\n", encoding="utf-8"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        src = importlib.import_module("apidoc_case_src")
        again = importlib.import_module("apidoc_case_reexport")
        got = {n: api_doc.constant_source(src, n) for n in ("ABOVE", "TRAILING", "BELOW", "HIGH", "NONE", "GUARDED")}
        assert {n: (c.line, c.doc) for n, c in got.items()} == {
            "ABOVE": (6, "Above, first line; second line."),
            "TRAILING": (7, "on the same line"),
            "BELOW": (8, "A string just below."),
            "HIGH": (10, "a pair"),
            "NONE": (12, ""),
            "GUARDED": (15, "inside an if"),
        }
        renamed = api_doc.constant_source(again, "RENAMED")
        assert (renamed.module, renamed.line, renamed.doc) == ("apidoc_case_src", 6, "Above, first line; second line.")
        assert api_doc.constant_source(again, "NONE").module == "apidoc_case_src"
        assert api_doc.constant_source(again, "LOCAL").doc == ""
        assert api_doc.constant_source(again, "MISSING") is None
    finally:
        sys.modules.pop("apidoc_case_src", None)
        sys.modules.pop("apidoc_case_reexport", None)


def test_own_doc_ignores_inherited_and_generated_docstrings():
    class Base:
        """Base doc."""

    class Child(Base):
        pass

    @dataclasses.dataclass
    class Bare:
        x: int
        size: tuple[int, int] = (1, 2)

    Pair = collections.namedtuple("Pair", "a b")

    @dataclasses.dataclass
    class Written:
        """Written doc.

        More."""

        x: int

    def f():
        """Indented
        doc."""

    # what dataclass and namedtuple make up, which must not count
    assert Bare.__doc__ == "Bare(x: 'int', size: 'tuple[int, int]' = (1, 2))" and Pair.__doc__ == "Pair(a, b)"
    assert [api_doc.own_doc(o) for o in (Base, Child, Bare, Pair, Written, f)] == [
        "Base doc.",
        "",
        "",
        "",
        "Written doc.\n\nMore.",
        "Indented\ndoc.",
    ]
    assert api_doc.first_paragraph("One\ntwo.\n\nThree.") == "One two."
    assert api_doc.first_paragraph("Usage::\n\n    code") == "Usage:"
    assert api_doc.summary_line("Wraps onto\nthe next line.\nNot this.\n\nOther.") == "Wraps onto the next line."
    assert api_doc.summary_line("No full stop\nat all\n\nOther.") == "No full stop at all"
    assert api_doc.summary_line("Ends here.\nNot this.") == "Ends here."


def test_values_and_signatures_have_no_machine_specific_text():
    sentinel = object()
    assert "0x" in repr(sentinel)
    assert api_doc.value_repr(sentinel) == "..."
    assert api_doc.value_repr(frozenset({"b", "a", "c"})) == "frozenset({'a', 'b', 'c'})"
    assert api_doc.value_repr({"k": (1,), "s": {2, 1}}) == "{'k': (1,), 's': {1, 2}}"
    assert api_doc.value_repr(api_doc.PACKAGE_DIR / "configs") == "<package deepfuse>/configs"
    assert api_doc.value_repr(Path.home() / "x") == "..."
    assert api_doc.value_repr(Path("rel/x")) == "Path('rel/x')"

    def g(a: int, b=sentinel, *, c: str | None = None, d=frozenset({2, 1})) -> float:
        """G."""
        return 0.0

    assert api_doc.signature(g) == "(a: int, b=..., *, c: str | None = None, d=frozenset({1, 2})) -> float"

    @dataclasses.dataclass
    class D:
        x: int = 1

    assert api_doc.signature(D) == "(x: int = 1)"  # a class: its constructor, no return annotation

    class E(ValueError):
        pass

    assert api_doc.signature(E) == "(*args)"
    assert api_doc.kind_of(E) == "class" and api_doc.kind_of(g) == "function"
    assert api_doc.kind_of(ast) == "module" and api_doc.kind_of(3) == "constant"


# --- the page --------------------------------------------------------------------------------------
def test_page_is_up_to_date(sections):
    page = api_doc.render(sections)
    current = PAGE.read_text(encoding="utf-8") if PAGE.is_file() else ""
    if current != page:
        lines = difflib.unified_diff(
            current.splitlines(keepends=True),
            page.splitlines(keepends=True),
            fromfile="docs/api.md",
            tofile="generated",
        )
        diff = "".join(list(lines)[:40])
        pytest.fail(f"docs/api.md is stale; regenerate it with `{REGENERATE}`\n{diff}")


def test_check_flag_reports_a_stale_page(tmp_path, monkeypatch, capsys):
    stale = tmp_path / "api.md"
    monkeypatch.setattr(api_doc, "API_MD", stale)
    stale.write_text("# API reference\n\nold text\n", encoding="utf-8")
    assert api_doc.main(["--check"]) == 1
    out, err = capsys.readouterr()
    assert "-old text" in out and "+## deepfuse" in out and REGENERATE in err
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert api_doc.main([]) == 0
    stale.write_text(buf.getvalue(), encoding="utf-8")
    assert api_doc.main(["--check"]) == 0
    assert capsys.readouterr().out == ""


def test_page_has_every_module_and_name_and_no_runnable_code(sections):
    text = PAGE.read_text(encoding="utf-8")
    headings = {ln for ln in text.splitlines() if ln.startswith("#")}
    for s in sections:
        assert f"## {s.module}" in headings
        for e in s.entries:
            assert any(h.startswith(f"### `{s.module}.{e.name}` ({e.kind}") for h in headings), (s.module, e.name)
    assert "generated by `scripts/api_doc.py`" in text.lower()
    # only ```text fences: tests/test_docs.py executes ```python ones
    fences = [ln.strip() for ln in text.splitlines() if ln.lstrip().startswith("```")]
    assert fences and set(fences) == {"```text", "```"}
    assert " at 0x" not in text and "PosixPath" not in text


# --- the package's __all__ lists -------------------------------------------------------------------
def _modules_with_all_in_source() -> set[str]:
    """Public modules whose source assigns ``__all__`` at module level, found by reading the files
    (not by importing them, as the generator does)."""
    root = REPO / "python"
    found = set()
    for path in (root / "deepfuse").rglob("*.py"):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for stmt in tree.body:
            targets = stmt.targets if isinstance(stmt, ast.Assign) else [getattr(stmt, "target", None)]
            if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
                found.add(".".join(parts))
    return found


def test_generator_covers_every_public_module_with_all():
    covered = [m.__name__ for m in api_doc.public_modules()]
    source = _modules_with_all_in_source()
    assert len(source) > 20 and {"deepfuse", "deepfuse.data.h36m", "deepfuse.synth"} <= source
    assert sorted(covered) == sorted(source)
    assert covered[0] == "deepfuse" and covered == sorted(covered, key=lambda n: n.split("."))


def test_every_name_in_all_resolves_once():
    dangling, repeated = [], []
    for mod in api_doc.public_modules():
        names = list(mod.__all__)
        repeated += [f"{mod.__name__}.{n}" for n in sorted(set(names)) if names.count(n) > 1]
        for name in names:
            try:
                getattr(mod, name)
            except AttributeError:
                dangling.append(f"{mod.__name__}.{name}")
    assert not dangling, f"__all__ lists names the module lacks: {dangling}"
    assert not repeated, f"__all__ lists names twice: {repeated}"


def test_every_public_name_has_a_docstring(sections):
    missing = set()
    for s in sections:
        for e in s.entries:
            if not e.doc:
                missing.add(f"{e.defined_in or s.module}.{e.name} ({e.kind})")
    assert not missing, (
        "public names without a docstring (a constant: a `#:` comment above its assignment):\n"
        + "\n".join(sorted(missing))
    )
    # the helpers agree with a direct look at a few names
    tc = importlib.import_module("deepfuse.data.totalcapture")
    assert api_doc.constant_source(tc, "SEEN_SUBJECTS").module == "deepfuse.skeleton"
