"""Deprecated aliases of moved public names, resolved lazily by a package's ``__getattr__``.

A moved name keeps working from its old home for one release: the old package's module-level
``__getattr__`` (PEP 562) imports the new home only when the old name is used, and warns with
a ``DeprecationWarning`` that names the new home (the move is listed in ``CHANGELOG.md``).
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping
from typing import Any


def moved_names(package: str, moves: Mapping[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` that resolves ``moves[name]`` (the new module) with a warning.

    Examples:
        >>> getattr_ = moved_names("old.package", {"sqrt": "math"})
        >>> import warnings
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     root = getattr_("sqrt")
        >>> root(4.0), str(caught[0].message)
        (2.0, 'old.package.sqrt moved to math.sqrt; the old name will be removed in the next release.')
    """

    def __getattr__(name: str) -> Any:
        if name not in moves:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        warnings.warn(f"{package}.{name} moved to {moves[name]}.{name}; the old name will be removed in the next "
                      "release.", DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(moves[name]), name)

    return __getattr__
