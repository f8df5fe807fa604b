"""Adapter mapping DHVR (Deep Hough Voting) onto pcr-tta's registration protocol.

Accepts either

* the native pure-PyTorch :class:`pcr_tta.backbones.dhvr.DHVRModel`, or
* an object with the official ``DHVR`` interface (a plain class): attributes ``feature_extractor`` (DHVR's FCGF
  wrapper with ``extract_feature(xyz, coords, feats) -> (F, xyz_down)``, or any ``(N, 3) -> (N, C)`` module),
  ``refine_model`` (the 6-D refiner) and a method ``register(pcd0, pcd1)``.

For an official object the adapter runs pcr-tta's Hough pipeline on the object's own networks. A MinkowskiEngine
refiner is fed a 6-D SparseTensor of the vote counts through a shim; MinkowskiEngine is imported only when that
refiner is called. The official DHVR module is never imported (its ``knn`` module creates faiss GPU resources at
import time), and its ``register`` -- which drops into ``pdb.set_trace()`` on any exception -- runs only through
the explicit :meth:`DHVRAdapter.official_register`.

Transforms are ``T_target_source`` (4x4, ``y = R x + t``, source -> target, metres).
"""

from __future__ import annotations

from collections.abc import Mapping
from os import PathLike
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from pcr_tta.backbones.dhvr import DHVRConfig, DHVRModel, HoughRefiner
from pcr_tta.matching import nearest_neighbors
from pcr_tta.types import RegistrationResult

from ._checkpoint import CheckpointError, load_checkpoint, strip_prefix
from ._common import DelegatingAdapter, has_minkowski_kernels, load_graph_net, official_transform
from .dgr import import_minkowski, is_minkowski_module

__all__ = ["DHVRAdapter"]


class _ExtractFeatureEncoder(nn.Module):
    """(N, 3) points -> (N, C) features via DHVR's ``feature_extractor.extract_feature`` (no gradient)."""

    def __init__(self, extractor: Any, voxel_size: float) -> None:
        super().__init__()
        self.extractor = extractor
        self.voxel_size = voxel_size
        inner = getattr(extractor, "model", None)
        if isinstance(inner, nn.Module):
            self.net = inner  # registered so its parameters are visible to adaptation and parameter groups

    def forward(self, points: Tensor) -> Tensor:
        xyz = points.detach().to(torch.float64).cpu().numpy()
        feats, xyz_down = self.extractor.extract_feature(xyz, None, None)
        feats = torch.as_tensor(feats.detach() if isinstance(feats, Tensor) else np.asarray(feats))
        xyz_down = torch.as_tensor(np.asarray(xyz_down.cpu() if isinstance(xyz_down, Tensor) else xyz_down))
        # The extractor voxelises again (possibly reordering rows); map its rows back onto ours.
        idx, dist = nearest_neighbors(points.detach().to(torch.float64).cpu(), xyz_down.to(torch.float64))
        if bool((dist > 1e-3 * self.voxel_size).any()):
            raise ValueError(
                f"feature_extractor.extract_feature dropped {int((dist > 1e-3 * self.voxel_size).sum())} of "
                f"{points.shape[0]} points; its voxel size must equal the adapter's ({self.voxel_size} m)"
            )
        return feats[idx].to(device=points.device, dtype=points.dtype)


class _MinkowskiRefiner(nn.Module):
    """(B, 6) bin coordinates + (B,) counts -> (B,) logits through DHVR's official 6-D sparse refiner."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, coords: Tensor, counts: Tensor) -> Tensor:
        ME = import_minkowski(f"DHVR's 6-D refiner ({type(self.net).__name__})")
        bcoords = torch.cat([torch.zeros_like(coords[:, :1]), coords], dim=1).int()
        out = self.net(ME.SparseTensor(counts.float().unsqueeze(1), coordinates=bcoords))
        return out.features_at_coordinates(bcoords.float()).reshape(-1).to(counts.dtype)


def _looks_official_dhvr(obj: Any) -> bool:
    return hasattr(obj, "feature_extractor") and hasattr(obj, "refine_model") and callable(getattr(obj, "register", None))


def _unwrap(module: nn.Module) -> nn.Module:
    if isinstance(module, _MinkowskiRefiner):
        return module.net
    if isinstance(module, _ExtractFeatureEncoder):
        return getattr(module, "net", module)
    return module


class DHVRAdapter(DelegatingAdapter):
    """DHVR on pcr-tta's protocol (native :class:`~pcr_tta.backbones.dhvr.DHVRModel` or an official object).

    All stages delegate to an inner :class:`DHVRModel` (``self.model``); its ``encoder`` is the ``"shared"`` group.
    ``inlier_logits`` are DHVR pseudo logits (agreement with the Hough estimate, no gradient); see
    :mod:`pcr_tta.backbones.dhvr` for what is differentiable.

    Args:
        model: a ``DHVRModel`` or an object with ``feature_extractor``, ``refine_model`` and ``register``.
        voxel_size: metres, for an official object (default: its ``voxel_size``, else 0.05).
        config: :class:`~pcr_tta.backbones.dhvr.DHVRConfig` for an official object (default: DHVR's values, with
            ``num_trial``, ``r_binsize`` and ``t_binsize`` read from the object when present).
    """

    match_mode = "bidirectional"

    def __init__(self, model: Any, *, voxel_size: float | None = None, config: DHVRConfig | None = None) -> None:
        super().__init__()
        self.official: Any = None
        if isinstance(model, DHVRAdapter):
            model = model.model
        if isinstance(model, DHVRModel):
            inner = model
        elif _looks_official_dhvr(model):
            voxel = float(voxel_size if voxel_size is not None else getattr(model, "voxel_size", 0.05))
            fe = model.feature_extractor
            if isinstance(fe, nn.Module) and not is_minkowski_module(fe):
                encoder: nn.Module = fe
            elif callable(getattr(fe, "extract_feature", None)):
                encoder = _ExtractFeatureEncoder(fe, voxel)
            else:
                raise TypeError(
                    "official DHVR object: feature_extractor must have extract_feature(xyz, coords, feats) or be an "
                    f"(N, 3) -> (N, C) torch.nn.Module, got {type(fe).__name__}"
                )
            ref = model.refine_model
            if not isinstance(ref, nn.Module):
                raise TypeError(f"official DHVR object: refine_model must be a torch.nn.Module, got {type(ref).__name__}")
            refiner = _MinkowskiRefiner(ref) if is_minkowski_module(ref) else ref
            if config is None:
                config = DHVRConfig(
                    num_trial=int(getattr(model, "num_trial", DHVRConfig.num_trial)),
                    r_binsize=float(getattr(model, "r_binsize", DHVRConfig.r_binsize)),
                    t_binsize=float(getattr(model, "t_binsize", DHVRConfig.t_binsize)),
                )
            inner = DHVRModel(encoder, refiner, voxel_size=voxel, config=config)
            self.official = model
        else:
            raise TypeError(
                "DHVRAdapter needs a pcr_tta.backbones.dhvr.DHVRModel or an object with the official DHVR interface "
                f"(attributes feature_extractor, refine_model and a register(pcd0, pcd1) method); got {type(model).__name__}"
            )
        self.model = inner
        self.max_correspondences = inner.max_correspondences
        self.inlier_threshold = inner.inlier_threshold

    # ------------------------------------------------------------------------------------------- stages
    def forward(self, source: Tensor, target: Tensor, generator: torch.Generator | None = None) -> RegistrationResult:
        """Register ``source`` ``(N, 3)`` onto ``target`` ``(M, 3)`` with pcr-tta's Hough pipeline."""
        return self.model(source, target, generator)

    def adaptable_modules(self) -> dict[str, nn.Module]:
        """The networks adaptation may update: ``{"encoder": feature network, "refiner": vote refiner}``."""
        return {"encoder": _unwrap(self.model.encoder), "refiner": _unwrap(self.model.refiner)}

    def official_register(self, pcd0: Any, pcd1: Any) -> Tensor:
        """Run the official object's ``register(pcd0, pcd1)`` (float64 ``(4, 4)``); native: ``forward``'s transform.

        Beware: the official ``register`` enters ``pdb.set_trace()`` on any exception (blocking a batch job).
        """
        if self.official is None:
            return self._native_register(pcd0, pcd1)
        T = self.official.register(pcd0, pcd1)
        if isinstance(T, tuple):  # DHVR's training module expects (T, time); tolerate both
            T = T[0]
        return official_transform(T)

    # ------------------------------------------------------------------------------------------ checkpoints
    def checkpoint_dict(self) -> dict[str, Any]:
        """The refiner in DHVR's Lightning layout: ``{"state_dict": {"model.<key>": tensor}}``."""
        sd = _unwrap(self.model.refiner).state_dict()
        return {"state_dict": {f"model.{k}": v for k, v in sd.items()}}

    @classmethod
    def from_checkpoint(
        cls,
        path: str | PathLike,
        sha256: str | None = None,
        trusted: bool = False,
        *,
        encoder: nn.Module | None = None,
        voxel_size: float = 0.05,
        config: DHVRConfig | None = None,
        map_location: Any = "cpu",
    ) -> "DHVRAdapter":
        """Build a native DHVR model from a Lightning checkpoint (refiner weights under ``state_dict`` with a
        ``model.`` prefix, stripped with :func:`~pcr_tta.adapters._checkpoint.strip_prefix`).

        DHVR checkpoints hold only the refiner, so the encoder must be supplied (e.g. FCGF loaded from DGR/FCGF
        weights). DHVR's official refiner is a MinkowskiEngine 6-D sparse ConvNet whose weights cannot load into
        :class:`HoughRefiner` (a k-NN graph approximation): that raises :class:`CheckpointError`.

        Raises:
            ValueError: ``encoder`` is missing.
            CheckpointError: not a Lightning/refiner checkpoint, or official MinkowskiEngine refiner weights.
        """
        if encoder is None:
            raise ValueError(
                "DHVR checkpoints contain only the Hough refiner; pass encoder=... (an (N, 3) -> (N, C) module, e.g. "
                "FCGF loaded from DGR/FCGF weights)"
            )
        ckpt = load_checkpoint(path, sha256=sha256, trusted=trusted, map_location=map_location)
        sd = ckpt.get("state_dict", ckpt)
        if not isinstance(sd, Mapping):
            raise CheckpointError(f"{path}: 'state_dict' is a {type(sd).__name__}, expected a mapping")
        sd = strip_prefix(sd, "model.", drop_others=True)
        if not sd:
            raise CheckpointError(f"{path}: no 'model.'-prefixed keys; not a DHVR Lightning checkpoint")
        if has_minkowski_kernels(sd):
            raise CheckpointError(
                f"{path}: holds DHVR's official 6-D sparse ConvNet refiner (MinkowskiEngine '*.kernel' tensors). "
                "It cannot be loaded into pcr-tta's HoughRefiner, a k-NN graph approximation with a different "
                "architecture; run the official DHVR object through DHVRAdapter(obj) instead."
            )
        refiner = load_graph_net(
            sd, HoughRefiner, path=path, what="the refiner state_dict", official="an official DHVR one"
        )
        return cls(DHVRModel(encoder, refiner, voxel_size=voxel_size, config=config))
