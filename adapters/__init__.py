"""Adapters that map official registration backbones (PointDSC, DGR, DHVR) onto pcr-tta's protocol.

Imports are lazy: ``import pcr_tta.adapters`` never imports MinkowskiEngine, faiss or the backbones themselves;
each adapter class is loaded on first attribute access.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["PointDSCAdapter", "DGRAdapter", "DHVRAdapter"]

_LOCATIONS = {
    "PointDSCAdapter": ".pointdsc",
    "DGRAdapter": ".dgr",
    "DHVRAdapter": ".dhvr",
}


def __getattr__(name: str) -> Any:
    if name in _LOCATIONS:
        module = importlib.import_module(_LOCATIONS[name], __name__)
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(list(globals()) + __all__)
