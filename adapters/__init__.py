"""Adapters that map official registration backbones (PointDSC, DGR, DHVR) onto pcr-tta's protocol.

Imports are lazy: ``import pcr_tta.adapters`` never imports MinkowskiEngine, faiss or the backbones themselves;
each adapter class is loaded on first attribute access.
"""

from __future__ import annotations

from pcr_tta._lazy import lazy_exports

__all__ = ["PointDSCAdapter", "DGRAdapter", "DHVRAdapter"]

_LOCATIONS = {
    "PointDSCAdapter": ".pointdsc",
    "DGRAdapter": ".dgr",
    "DHVRAdapter": ".dhvr",
}

__getattr__, __dir__ = lazy_exports(__name__, _LOCATIONS)
