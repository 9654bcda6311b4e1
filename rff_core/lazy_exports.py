"""Package namespaces that import their modules on first use (PEP 562).

``rff_core.collect`` re-exports SAC training, and with it torch and stable-baselines3. ``rff_core.experiments``
re-exports the audits, and with them scipy. Importing either package, even for one light submodule such as
``rff_core.collect.profiles``, used to load all of that. So ``rff --help``, which only builds the argument parsers,
took 3.4 s. With :func:`lazy_exports`, a name is imported from its module the first time it is read from the
package, and submodules load only what they import themselves.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, Sequence[str]]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for ``package``. ``exports`` maps a module to the names the package
    re-exports from it."""
    where = {name: module for module, names in exports.items() for name in names}
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str) -> Any:
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value  # later reads are plain attribute lookups
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__, sorted(where)
