"""Lazy package exports (PEP 562): a package names what it offers; a name's module is imported on first use.

The packages whose modules load Warp, torch, MuJoCo or Zarr (``contact``, ``vision``, ``replay``,
``dataset``) export through this, so that importing one light module of theirs (a config dataclass)
stays light: ``fbi-data`` registers every subcommand and derives its options from those configs, and
reports a bad argument, without loading a kernel or a store library.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable


class _LazyPackage(types.ModuleType):
    """A package whose export shares its name with a submodule (``fbi_data.replay.plan``, the function, from
    ``plan.py``): importing the submodule must not replace the export on the package, as Python's import
    does by default (an eager ``from .plan import plan`` in ``__init__`` used to undo that)."""

    _lazy_exports: dict[str, str] = {}

    def __setattr__(self, name: str, value: object) -> None:
        if (isinstance(value, types.ModuleType) and name in self._lazy_exports
                and value.__name__ == f"{self.__name__}.{name}"):
            return
        super().__setattr__(name, value)


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package``: ``exports`` maps a public name to the module defining it."""

    module_of_package = sys.modules[package]
    module_of_package.__class__ = _LazyPackage
    module_of_package._lazy_exports = exports

    def __getattr__(name: str) -> object:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)  # the next access is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return __getattr__, __dir__
