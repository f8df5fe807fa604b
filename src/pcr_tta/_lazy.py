"""Lazy attribute loading for namespace packages (keeps heavy imports such as Open3D off the import path)."""

from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping


def lazy_exports(package: str, locations: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """Return ``(__getattr__, __dir__)`` for ``package`` that import ``locations[name]`` on first access."""

    def __getattr__(name: str) -> Any:
        if name in locations:
            return getattr(importlib.import_module(locations[name], package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(locations)

    return __getattr__, __dir__
