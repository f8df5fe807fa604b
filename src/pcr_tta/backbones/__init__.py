"""Native re-implementations of the paper's backbones in pure PyTorch (no MinkowskiEngine, faiss or CUDA ops).

Imported lazily: ``from pcr_tta.backbones import FCGFEncoder`` loads only the FCGF module.
"""

from __future__ import annotations

from pcr_tta._lazy import lazy_exports

_LOCATIONS = {
    "CoordinateCache": ".sparse",
    "SparseTensor": ".sparse",
    "SparseConv3d": ".sparse",
    "SparseConvTranspose3d": ".sparse",
    "SparseConvolution": ".sparse",
    "SparseConvolutionTranspose": ".sparse",
    "FCGFConfig": ".fcgf",
    "FCGFEncoder": ".fcgf",
    "ResUNetBN2C": ".fcgf",
    "from_official_state_dict": ".fcgf",
    "load_official_checkpoint": ".fcgf",
    "hardest_contrastive_loss": ".losses",
    "positive_pairs": ".losses",
    "PointDSC": ".pointdsc",
    "PointDSCModel": ".pointdsc",
    "pointdsc_loss": ".pointdsc",
    "DGRConfig": ".dgr",
    "DGRInlierNet": ".dgr",
    "DGRSparseInlierNet": ".dgr",
    "KNNGraphInlierNet": ".dgr",
    "DGRModel": ".dgr",
    "FPFHEncoder": ".dgr",
    "DHVRConfig": ".dhvr",
    "DHVRModel": ".dhvr",
    "HoughRefiner": ".dhvr",
    "DHVRSparseRefiner": ".dhvr",
}

__all__ = sorted(_LOCATIONS)

__getattr__, __dir__ = lazy_exports(__name__, _LOCATIONS)
