"""Lazy package exports (PEP 562), so that importing a stage package for its settings does not import the
stage's heavy dependencies (torch, syncmatch, scipy, pycolmap): a package ``__init__`` names which submodule
holds each of its public names, and the submodule is imported the first time one of them is read.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(package: str, names: Mapping[str, str], namespace: dict[str, Any]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package`` whose public ``names`` map to submodules (``".extract"``).

    A name read once is stored in the package's ``namespace`` (its ``globals()``), so later reads are plain
    attribute lookups; names that are neither there nor in ``names`` raise AttributeError as usual.
    """

    def __getattr__(name: str) -> Any:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module, package), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(names))

    return __getattr__, __dir__
