"""Every public function, class, method and property a user reaches has a docstring.

"Reached" means: listed in the ``__all__`` of a public module (``deepfuse`` or any submodule whose
last name part does not start with ``_``), or an entry of ``vars(cls)`` not starting with ``_``
of such a class that is a function, a property, a classmethod or a staticmethod. Without a
docstring ``help()`` in a notebook shows nothing for it.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import types
from collections.abc import Iterable

import deepfuse


def _public_modules() -> list[types.ModuleType]:
    mods = [deepfuse]
    for info in pkgutil.walk_packages(deepfuse.__path__, "deepfuse."):
        if info.name.rsplit(".", 1)[-1].startswith("_"):
            continue
        mods.append(importlib.import_module(info.name))
    return mods


def _has_doc(obj: object) -> bool:
    return bool((getattr(obj, "__doc__", None) or "").strip())


def _undocumented(modules: Iterable[types.ModuleType]) -> list[str]:
    """Sorted ``module.Class.member`` names (of the defining module, so a re-export is listed
    once) of what ``modules`` export without a docstring."""
    missing: set[str] = set()
    for mod in modules:
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name, None)
            if not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue
            where = f"{obj.__module__}.{obj.__qualname__}"
            if not _has_doc(obj):
                missing.add(where)
            if not inspect.isclass(obj):
                continue
            for attr, value in vars(obj).items():
                if attr.startswith("_"):
                    continue
                func = value.__func__ if isinstance(value, (classmethod, staticmethod)) else value
                if (inspect.isfunction(func) or isinstance(func, property)) and not _has_doc(func):
                    missing.add(f"{where}.{attr}")
    return sorted(missing)


def test_checker_finds_missing_docstrings() -> None:
    """The walk itself: undocumented functions, classes, methods, properties and classmethods are
    listed, documented and private ones are not."""
    mod = types.ModuleType("fake_mod")

    class Documented:
        """Has one."""

        def method(self) -> None:
            """Has one."""

        def bare(self) -> None:
            pass

        @property
        def prop(self) -> int:
            return 1

        @classmethod
        def make(cls) -> None:
            pass

        @staticmethod
        def helper() -> None:
            """Has one."""

        def _private(self) -> None:
            pass

    class Bare:
        pass

    def func() -> None:
        pass

    def documented_func() -> None:
        """Has one."""

    for obj in (Documented, Bare, func, documented_func):
        obj.__module__ = "fake_mod"
        setattr(mod, obj.__name__, obj)
    mod.__all__ = ["Documented", "Bare", "func", "documented_func", "NOT_CALLABLE"]
    mod.NOT_CALLABLE = 3
    prefix = "fake_mod.test_checker_finds_missing_docstrings.<locals>."
    assert _undocumented([mod]) == [
        prefix + "Bare",
        prefix + "Documented.bare",
        prefix + "Documented.make",
        prefix + "Documented.prop",
        prefix + "func",
    ]


def test_public_api_has_docstrings() -> None:
    missing = _undocumented(_public_modules())
    assert not missing, (
        f"{len(missing)} public function(s), class(es), method(s) or propert(ies) without a docstring "
        "(help() shows nothing for them):\n  " + "\n  ".join(missing)
    )
