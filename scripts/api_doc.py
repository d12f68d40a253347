"""Write docs/api.md, the API reference, from the package itself.

Usage (from the repository root)::

    .venv/bin/python scripts/api_doc.py > docs/api.md    # regenerate
    .venv/bin/python scripts/api_doc.py --check           # exit 1 with a diff when docs/api.md is stale

Covered: ``deepfuse`` and every submodule that defines ``__all__`` (a module any part of whose name
starts with ``_`` is private and skipped), one section per module in name order. Each name of a
module's ``__all__``, in ``__all__`` order, gets its kind (module, class, function or constant), its
signature (a class: its constructor; a constant: its value, or its type and size when the value is
long) and the first paragraph of its docstring. A constant's docstring is its ``#:`` comment (the
lines just above the assignment, or after it on the same line) or a string literal just below the
assignment, looked up through ``from ... import`` re-exports.

The output depends only on the source: reprs holding a memory address (``<object at 0x...>``) become
``...``, paths inside the package are written relative to it, set elements are sorted. Importing
the package needs no GPU; the optional extras (torch, av, ...) must be installed, as in the
development environment.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import functools
import importlib
import importlib.util
import inspect
import pkgutil
import re
import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
API_MD = REPO / "docs" / "api.md"
REGENERATE = ".venv/bin/python scripts/api_doc.py > docs/api.md"

# the working tree's package, not some other installed copy
if str(REPO / "python") not in sys.path:
    sys.path.insert(0, str(REPO / "python"))

import deepfuse  # noqa: E402 - after the path set-up above

PACKAGE_DIR = Path(deepfuse.__file__).resolve().parent
MAX_VALUE_CHARS = 100
_ADDRESS = re.compile(r"\bat 0x[0-9a-fA-F]+|<[^<>]*0x[0-9a-fA-F]{6,}[^<>]*>")


@dataclass(frozen=True)
class Entry:
    """One public name of one module: what the page says about it."""

    name: str
    kind: str  # "module", "class", "function" or "constant"
    signature: str  # call signature ("(a, b=1)"), a constant's "= value" or description, "" for a module
    doc: str  # first paragraph of the docstring, "" when there is none
    defined_in: str  # module that defines it ("" when that is the module listing it, or unknown)


@dataclass(frozen=True)
class Section:
    """One module: its name, the first line of its docstring and its public names."""

    module: str
    summary: str
    entries: tuple[Entry, ...]


# --- which modules ------------------------------------------------------------------------------
def public_modules() -> list[types.ModuleType]:
    """``deepfuse`` and its importable submodules with an ``__all__``, none private, sorted by name."""
    names = ["deepfuse"]
    for info in pkgutil.walk_packages(deepfuse.__path__, "deepfuse."):
        if any(part.startswith("_") for part in info.name.split(".")):
            continue
        names.append(info.name)
    mods = [importlib.import_module(n) for n in names]
    return sorted((m for m in mods if hasattr(m, "__all__")), key=lambda m: m.__name__.split("."))


# --- reprs that do not depend on the machine ------------------------------------------------------
class _Raw(str):
    """Text that ``inspect`` prints as is (no quotes) where it prints an annotation or a default."""

    __slots__ = ()

    def __repr__(self) -> str:
        return str(self)


def value_repr(value: Any) -> str:
    """``repr(value)`` made reproducible: sorted sets, package-relative paths, no memory addresses."""
    if isinstance(value, (set, frozenset)):
        items = sorted(value_repr(v) for v in value)
        if not items:
            return f"{type(value).__name__}()"
        inner = "{" + ", ".join(items) + "}"
        return inner if type(value) is set else f"{type(value).__name__}({inner})"
    if isinstance(value, tuple) and type(value) is tuple:
        inner = ", ".join(value_repr(v) for v in value)
        return f"({inner},)" if len(value) == 1 else f"({inner})"
    if isinstance(value, list) and type(value) is list:
        return "[" + ", ".join(value_repr(v) for v in value) + "]"
    if isinstance(value, dict) and type(value) is dict:
        return "{" + ", ".join(f"{value_repr(k)}: {value_repr(v)}" for k, v in value.items()) + "}"
    if isinstance(value, Path):
        return _path_repr(value)
    text = repr(value)
    return "..." if _ADDRESS.search(text) or _names_machine_path(text) else text


def _path_repr(path: Path) -> str:
    try:
        inside = path.resolve().relative_to(PACKAGE_DIR)
    except ValueError:
        return "..." if path.is_absolute() else f"Path({str(path)!r})"
    return f"<package deepfuse>/{inside.as_posix()}" if inside.parts else "<package deepfuse>"


_MACHINE_PATHS = tuple(str(p) for p in (REPO, PACKAGE_DIR, Path.home()) if len(p.parts) > 1)


def _names_machine_path(text: str) -> bool:
    return any(p in text for p in _MACHINE_PATHS)


def _short_value(value: Any) -> str:
    """A constant's value as ``"= <repr>"``, or its type and size (``"a dict of 6 keys"``) when the
    value is long."""
    text = value_repr(value)
    if len(text) <= MAX_VALUE_CHARS and "\n" not in text:
        return f"= {text}"
    return _described(value)


def _described(value: Any) -> str:
    kind = f"{type(value).__module__}.{type(value).__qualname__}".removeprefix("builtins.")
    shape = getattr(value, "shape", None)
    if isinstance(shape, tuple):
        return f"`{kind}`, shape {shape}, dtype `{getattr(value, 'dtype', '?')}`"
    try:
        n = len(value)
    except TypeError:
        return f"`{kind}`"
    unit = "key" if isinstance(value, dict) else "item"
    return f"`{kind}` of {n} {unit}{'' if n == 1 else 's'}"


# --- signatures -----------------------------------------------------------------------------------
def signature(obj: Any) -> str:
    """The call signature of a function or of a class's constructor, as ``(a: 'int', b=1)``.

    Annotations appear as written in the source (string annotations without their quotes), defaults
    through :func:`value_repr`. A class whose constructor has no Python signature (an exception
    without its own ``__init__``) gets ``(*args)`` if it is an exception, else ``(...)``.
    """
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return "(*args)" if inspect.isclass(obj) and issubclass(obj, BaseException) else "(...)"
    params = []
    for p in sig.parameters.values():
        changes: dict[str, Any] = {}
        if p.default is not inspect.Parameter.empty:
            changes["default"] = _Raw(value_repr(p.default))
        if isinstance(p.annotation, str):
            changes["annotation"] = _Raw(p.annotation)
        params.append(p.replace(**changes))
    ret = sig.return_annotation
    if isinstance(ret, str):
        ret = _Raw(ret)
    if inspect.isclass(obj):
        ret = inspect.Signature.empty
    text = str(sig.replace(parameters=params, return_annotation=ret))
    return "..." if _names_machine_path(text) else _ADDRESS.sub("...", text)


# --- docstrings -----------------------------------------------------------------------------------
def own_doc(obj: Any) -> str:
    """The docstring written for ``obj`` itself, cleaned; "" when there is none.

    Not inherited from a base class, and not the placeholder a dataclass or named tuple makes up
    (``Name(field, ...)``) when its class has none.
    """
    doc = obj.__doc__ if isinstance(obj, (type, types.ModuleType)) else inspect.getdoc(obj)
    if not isinstance(doc, str) or not doc.strip():
        return ""
    doc = inspect.cleandoc(doc)
    if inspect.isclass(obj):
        if any(doc == base.__doc__ for base in obj.__mro__[1:] if isinstance(base.__doc__, str)):
            return ""
        if doc in _placeholders(obj):
            return ""
    return doc


def _placeholders(cls: type) -> set[str]:
    """The docstrings that ``dataclass`` and ``namedtuple`` write for a class that has none."""
    out = set()
    try:
        out.add(cls.__name__ + str(inspect.signature(cls)).replace(" -> None", ""))
    except (TypeError, ValueError):
        pass
    fields = getattr(cls, "_fields", None)
    if isinstance(fields, tuple):
        out.add(f"{cls.__name__}({', '.join(fields)})")
    return out


def first_paragraph(doc: str) -> str:
    """The first paragraph of a cleaned docstring, joined into one line (a ``::`` lead-in keeps
    one colon)."""
    para = doc.strip().split("\n\n", 1)[0]
    text = " ".join(line.strip() for line in para.splitlines())
    return text[:-1] if text.endswith("::") else text


@dataclass(frozen=True)
class ConstantSource:
    """Where a module-level constant is assigned, and its docstring there ("" when it has none)."""

    module: str
    line: int
    doc: str


def summary_line(doc: str) -> str:
    """A docstring's summary: its first line, continued (within the first paragraph) while that
    line does not end a sentence."""
    out: list[str] = []
    for line in doc.strip().split("\n\n", 1)[0].splitlines():
        out.append(line.strip())
        if line.rstrip().endswith((".", ":", "!", "?")):
            break
    return " ".join(out)


def constant_source(module: types.ModuleType, name: str, _seen: frozenset[str] = frozenset()) -> ConstantSource | None:
    """Where module-level constant ``name`` of ``module`` is assigned, with its docstring.

    The docstring is its ``#:`` comment (contiguous ``#:`` lines just above the assignment, or a
    trailing ``#: ...`` on the assignment's first line) or a string literal just below the
    assignment. A name imported with ``from X import name`` is followed into ``X``. ``None`` when
    the assignment is not found (a name made by code the source does not show).
    """
    key = f"{module.__name__}.{name}"
    path = getattr(module, "__file__", None)
    if key in _seen or not path or not path.endswith(".py"):
        return None
    lines, body = _parsed(path)
    for i, stmt in enumerate(body):
        targets: list[ast.expr] = []
        if isinstance(stmt, ast.Assign):
            targets = stmt.targets
        elif isinstance(stmt, ast.AnnAssign):
            targets = [stmt.target]
        if any(isinstance(n, ast.Name) and n.id == name for t in targets for n in ast.walk(t)):
            return ConstantSource(module.__name__, stmt.lineno, _assignment_doc(lines, stmt, body[i + 1 : i + 2]))
        if isinstance(stmt, ast.ImportFrom):
            for alias in stmt.names:
                if (alias.asname or alias.name) == name:
                    pkg = module.__name__ if hasattr(module, "__path__") else module.__name__.rpartition(".")[0]
                    target = importlib.util.resolve_name("." * stmt.level + (stmt.module or ""), pkg)
                    try:
                        origin = importlib.import_module(target)
                    except ImportError:
                        return None
                    return constant_source(origin, alias.name, _seen | {key})
    return None


@functools.cache
def _parsed(path: str) -> tuple[list[str], list[ast.stmt]]:
    """The lines of a source file and its module-level statements (see :func:`_flat_body`)."""
    source = Path(path).read_text(encoding="utf-8")
    return source.splitlines(), _flat_body(ast.parse(source).body)


def _assignment_doc(lines: list[str], stmt: ast.stmt, after: list[ast.stmt]) -> str:
    above = []
    k = stmt.lineno - 2
    while k >= 0 and lines[k].lstrip().startswith("#:"):
        above.append(lines[k].lstrip()[2:].strip())
        k -= 1
    if above:
        return " ".join(reversed(above))
    trailing = re.search(r"#:\s*(.*)$", lines[stmt.lineno - 1])
    if trailing:
        return trailing.group(1).strip()
    nxt = after[0] if after else None
    if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
        return inspect.cleandoc(nxt.value.value)
    return ""


def _flat_body(body: list[ast.stmt]) -> list[ast.stmt]:
    """Module-level statements, those inside top-level ``if``/``try`` blocks included, in order."""
    out: list[ast.stmt] = []
    for stmt in body:
        if isinstance(stmt, ast.If):
            out += _flat_body(stmt.body) + _flat_body(stmt.orelse)
        elif isinstance(stmt, ast.Try):
            out += _flat_body(stmt.body)
            for handler in stmt.handlers:
                out += _flat_body(handler.body)
            out += _flat_body(stmt.orelse) + _flat_body(stmt.finalbody)
        else:
            out.append(stmt)
    return out


# --- the page -------------------------------------------------------------------------------------
def kind_of(obj: Any) -> str:
    """``module``, ``class``, ``function`` (anything else callable) or ``constant``."""
    if inspect.ismodule(obj):
        return "module"
    if inspect.isclass(obj):
        return "class"
    if callable(obj):
        return "function"
    return "constant"


def entry(module: types.ModuleType, name: str) -> Entry:
    """What the page says about ``module.name`` (which must exist)."""
    obj = getattr(module, name)
    kind = kind_of(obj)
    if kind == "constant":
        src = constant_source(module, name)
        doc, home = (src.doc, src.module) if src else ("", "")
        sig = _short_value(obj)
    else:
        doc = own_doc(obj)
        sig = "" if kind == "module" else signature(obj)
        home = "" if kind == "module" else getattr(obj, "__module__", "") or ""
    return Entry(
        name=name,
        kind=kind,
        signature=sig,
        doc=first_paragraph(doc) if doc else "",
        defined_in="" if home == module.__name__ else home,
    )


def sections() -> list[Section]:
    """Every covered module with its entries (``AttributeError`` for a name ``__all__`` lists but
    the module lacks)."""
    out = []
    for mod in public_modules():
        summary = summary_line(own_doc(mod))
        out.append(Section(mod.__name__, summary, tuple(entry(mod, n) for n in mod.__all__)))
    return out


def _anchor(title: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation but ``-`` and ``_`` dropped."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def _md_text(text: str) -> str:
    """Docstring prose safe in Markdown: ``<`` outside code spans does not start an HTML tag."""
    parts = re.split(r"(`+[^`]*`+)", text)
    return "".join(p if p.startswith("`") else p.replace("<", "&lt;") for p in parts)


def render(secs: list[Section]) -> str:
    """The Markdown page."""
    out = [
        "# API reference",
        "",
        "Generated by `scripts/api_doc.py` from the package's docstrings and `__all__` lists; do not",
        "edit by hand. `tests/test_api_doc.py` fails when this page differs from what the script",
        f"writes; regenerate it with `{REGENERATE}`.",
        "",
        "One section per public module (`deepfuse` and every submodule with an `__all__`), the names",
        "in `__all__` order: kind, signature (a class: its constructor; a constant: its value, or its",
        "type and size), the first paragraph of the docstring. `help(name)` shows the whole docstring.",
        "Signatures show annotations as written in the source; a default that has no stable text",
        "is written `...`.",
        "",
        "## Modules",
        "",
    ]
    for s in secs:
        out.append(f"- [`{s.module}`](#{_anchor(s.module)}): {_md_text(s.summary)}")
    covered = {s.module for s in secs}
    for s in secs:
        out += ["", f"## {s.module}", "", _md_text(s.summary), ""]
        for e in s.entries:
            where = f", from `{e.defined_in}`" if e.defined_in else ""
            out.append(f"### `{s.module}.{e.name}` ({e.kind}{where})")
            out.append("")
            if e.kind == "constant":
                if e.signature.startswith("= ") and "`" not in e.signature:
                    out += [f"`{e.name} {e.signature}`", ""]
                else:
                    out += [f"`{e.name}`: {e.signature.removeprefix('= ')}", ""]
            elif e.signature:
                out += ["```text", f"{e.name}{e.signature}", "```", ""]
            text = _md_text(e.doc) if e.doc else "*(no docstring)*"
            if e.kind == "module" and f"{s.module}.{e.name}" in covered:
                text += f" Section [`{s.module}.{e.name}`](#{_anchor(f'{s.module}.{e.name}')})."
            out += [text, ""]
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    """Print the page, or with ``--check`` compare it with docs/api.md (exit 1 and a diff if stale)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--check", action="store_true", help="exit 1 and print a diff when docs/api.md is stale")
    args = parser.parse_args(argv)
    page = render(sections())
    if not args.check:
        sys.stdout.write(page)
        return 0
    current = API_MD.read_text(encoding="utf-8") if API_MD.is_file() else ""
    if current == page:
        return 0
    diff = difflib.unified_diff(
        current.splitlines(keepends=True), page.splitlines(keepends=True), fromfile="docs/api.md", tofile="generated"
    )
    sys.stdout.writelines(diff)
    print(f"\ndocs/api.md is stale: regenerate it with `{REGENERATE}`", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main())
