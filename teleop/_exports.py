"""Lazy public names for a package's ``__init__`` (PEP 562), so that importing a package stays cheap.

    __getattr__, __dir__, __all__ = lazy_exports(__name__, {"teleop.robot": ("Robot",), ...})

A name is imported from its module on first access, then kept in the package's namespace. No name may be that
of one of the package's submodules: importing the submodule would rebind the name on the package
(tests/unit/test_public_api.py holds every package to this, and every name to importing).
"""

from __future__ import annotations

import importlib
import sys


def lazy_exports(package: str, exports: dict[str, tuple[str, ...]], eager: tuple[str, ...] = ()):
    """PEP 562 hooks for a package's public names.

    Args:
        package: the package's ``__name__``.
        exports: {module name: the names it provides}, imported on first access.
        eager: names the package imports itself (cheap modules); listed first in ``__all__``.

    Returns:
        (``__getattr__``, ``__dir__``, ``__all__``) for the package's namespace.
    """
    where = {name: module for module, names in exports.items() for name in names}

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)  # the next access finds it without this hook
        return value

    all_names = list(eager) + list(where)

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(all_names))

    return __getattr__, __dir__, all_names
