"""Lazy package exports: a package lists the names it offers and the submodule of each; a submodule is
imported when one of its names is first used, so importing one module of a package loads no others."""
from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str]):
    """A module ``__getattr__`` for package ``package`` (its ``__name__``): ``exports`` maps each offered name
    to the submodule (relative to the package) that defines it. Put ``__all__ = sorted(exports)`` beside it."""

    def __getattr__(name: str):
        if name in exports:
            return getattr(importlib.import_module(f".{exports[name]}", package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
